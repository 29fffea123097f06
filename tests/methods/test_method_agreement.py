"""The shared `uncertainty` option of the M-descriptor methods, and the student-run helpers."""

from __future__ import annotations

import pytest
import torch
from methods_toy import TinyNet, clouds
from torch import nn

from ualpr.errors import ConfigError, UalprError
from ualpr.methods import method_class
from ualpr.methods.agreement import AgreementOptions, checked_uncertainty
from ualpr.methods.base import parse_options
from ualpr.methods.dropout import MCDropout
from ualpr.methods.ensemble import Ensemble
from ualpr.methods.heads import descriptor_dim
from ualpr.methods.runs import (
    finish_student,
    load_student_weights,
    resume_student,
    save_student_state,
    write_method_json,
)

AGREEING = ("ensemble", "dropout", "packed", "distilled")


@pytest.mark.parametrize("name", AGREEING)
def test_every_agreeing_method_offers_the_same_checked_option(name) -> None:
    options = method_class(name).Options
    assert issubclass(options, AgreementOptions)
    assert parse_options(options, {"uncertainty": "variance"}, name).uncertainty == "variance"
    assert parse_options(options, {}, name).uncertainty == "similarity"
    with pytest.raises(ConfigError, match="'similarity' or 'variance', got 'spread'"):
        parse_options(options, {"uncertainty": "spread"}, name)


def test_variance_needs_two_descriptors_per_query() -> None:
    with pytest.raises(ConfigError, match="ensemble uncertainty 'variance' needs at least 2 "
                                          "members"):
        Ensemble([TinyNet(8)], uncertainty="variance")
    Ensemble([TinyNet(8), TinyNet(8, seed=1)], uncertainty="variance")
    with pytest.raises(ConfigError, match="at least 2 passes"):
        MCDropout([TinyNet(8, p=0.3)], passes=1, uncertainty="variance")
    assert checked_uncertainty("m", "variance", 2) == "variance"
    assert checked_uncertainty("m", "similarity", 1) == "similarity"
    with pytest.raises(ConfigError, match="got 'bogus'"):
        checked_uncertainty("m", "bogus", 5)


def test_descriptor_dim_runs_the_network_once_in_eval_mode() -> None:
    net = TinyNet(12).train()
    assert descriptor_dim(net) == 12
    assert not net.training
    assert descriptor_dim(TinyNet(5), clouds(3)) == 5


class _Student(nn.Module):
    def __init__(self, dim: int = 4) -> None:
        super().__init__()
        self.lin = nn.Linear(3, dim)


def _step(student: nn.Module, optim: torch.optim.Optimizer) -> float:
    loss = student.lin(torch.ones(2, 3)).pow(2).sum()
    optim.zero_grad()
    loss.backward()
    optim.step()
    return float(loss.detach())


def test_student_state_resumes_where_it_stopped(tmp_path) -> None:
    torch.manual_seed(0)
    student = _Student()
    optim = torch.optim.Adam(student.parameters(), lr=0.1)
    log = [_step(student, optim), _step(student, optim)]
    save_student_state(tmp_path / "state.pt", student, optim, log)

    torch.manual_seed(1)
    again = _Student()
    again_optim = torch.optim.Adam(again.parameters(), lr=0.1)
    assert resume_student(tmp_path / "state.pt", again, again_optim, "cpu", False) == []
    assert not torch.equal(again.lin.weight, student.lin.weight)
    assert resume_student(tmp_path / "state.pt", again, again_optim, "cpu", True) == log
    for k, v in student.state_dict().items():
        assert torch.equal(again.state_dict()[k], v)
    # the optimiser continues too: one more step of each gives the same weights
    _step(student, optim)
    _step(again, again_optim)
    assert torch.equal(again.lin.weight, student.lin.weight)
    assert resume_student(tmp_path / "missing.pt", again, again_optim, "cpu", True) == []


def test_finished_student_loads_and_a_wrong_one_is_named(tmp_path) -> None:
    student = _Student()
    record = {"method": "x", "complete": False}
    write_method_json(tmp_path, record)
    finish_student(tmp_path, student, record, [0.5, 0.25])
    assert record["complete"] and record["log"] == [{"epoch": 1, "loss": 0.5},
                                                   {"epoch": 2, "loss": 0.25}]
    loaded = load_student_weights(tmp_path, _Student().train())
    assert not loaded.training
    assert torch.equal(loaded.lin.weight, student.lin.weight)
    with pytest.raises(UalprError, match="student.safetensors: not this run's student"):
        load_student_weights(tmp_path, _Student(dim=5))

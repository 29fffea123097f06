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
from ualpr.methods.runs import TrainingClouds, load_run_weights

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


def test_a_finished_runs_weights_load_and_a_wrong_one_is_named(tmp_path) -> None:
    from ualpr.training.checkpoints import save_weights

    student = _Student()
    save_weights(tmp_path / "model.safetensors", student)
    loaded = load_run_weights(tmp_path, _Student().train(), "student weights",
                              "student.safetensors")
    assert not loaded.training
    assert torch.equal(loaded.lin.weight, student.lin.weight)
    with pytest.raises(UalprError, match="model.safetensors: not this run's student weights"):
        load_run_weights(tmp_path, _Student(dim=5), "student weights", "student.safetensors")
    # a run of an earlier ualpr keeps its weights under their old name
    (tmp_path / "model.safetensors").rename(tmp_path / "student.safetensors")
    again = load_run_weights(tmp_path, _Student(), "student weights", "student.safetensors")
    assert torch.equal(again.lin.weight, student.lin.weight)


def test_training_clouds_come_in_seeded_batches_without_a_single_cloud() -> None:
    import numpy as np

    from ualpr.training.distributed import DistContext

    dataset = [(torch.rand(16, 3), i) for i in range(9)]
    seen = []
    tc = TrainingClouds(dataset, 4, seed=3,
                        augment=lambda c, e, s, offset: seen.append((e, s, offset)) or c,
                        ctx=DistContext())
    first = tc.batches(1)
    assert [len(b) for b in first] == [4, 4]  # 9 clouds: the last single one is left out
    assert all(np.array_equal(a, b) for a, b in zip(first, tc.batches(1), strict=True))
    assert not all(np.array_equal(a, b) for a, b in zip(first, tc.batches(2), strict=True))
    order = np.random.default_rng([3, 0]).permutation(9)  # epoch 1 = the seed's 0th order
    np.testing.assert_array_equal(np.concatenate(first), order[:8])
    assert tc.clouds(first[0], epoch=1, step=0).shape == (4, 16, 3) and seen == [(0, 0, 0)]

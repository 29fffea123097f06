"""Trainers and embedding prepare PyTorch's CPU math first: a fixed thread count (MKL's dynamic
adjustment off) and warmed-up vector math (pytorch/pytorch#188792)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch

import ualpr.benchmark.runner as runner
import ualpr.methods.embedding as embedding
import ualpr.methods.train as method_train
import ualpr.training.trainer as trainer
from ualpr.reproducibility import fix_thread_count, prepare_cpu_math

# Reads MKL's dynamic flag in a fresh process, before and after fix_thread_count; prints
# "missing" on builds without MKL (then there is nothing to turn off).
_PROBE = """
import ctypes, os, torch
from ualpr.reproducibility import fix_thread_count
lib = ctypes.CDLL(os.path.join(os.path.dirname(torch.__file__), "lib", "libtorch_cpu.so"))
get = getattr(lib, "mkl_serv_get_dynamic", None)
if get is None:
    print("missing")
else:
    before = get()
    fix_thread_count()
    print(before, get(), torch.get_num_threads())
"""


def test_fix_thread_count_turns_mkl_dynamic_threads_off() -> None:
    env = {k: v for k, v in os.environ.items() if k not in ("MKL_DYNAMIC", "OMP_NUM_THREADS")}
    out = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True,
                         env=env, check=True).stdout.split()
    if out == ["missing"]:
        pytest.skip("this torch build exposes no MKL")
    before, after, threads = map(int, out)
    assert threads >= 1
    assert before == 1, "MKL starts with dynamic threads on: the hazard this module removes"
    assert after == 0


def test_bad_thread_count_is_refused_and_the_count_is_kept() -> None:
    with pytest.raises(ValueError, match="threads"):
        fix_thread_count(0)
    before = torch.get_num_threads()
    assert prepare_cpu_math() == before == torch.get_num_threads()


def test_warm_up_leaves_the_results_of_vector_math_unchanged() -> None:
    x = torch.rand(70_000, generator=torch.Generator().manual_seed(0)) + 0.1
    before = (x.log(), x.exp(), x.sqrt())
    prepare_cpu_math()
    for a, b in zip(before, (x.log(), x.exp(), x.sqrt()), strict=True):
        assert torch.equal(a, b)


class _Called(Exception):
    pass


def _refuse(*args, **kwargs):
    raise _Called


@pytest.mark.parametrize("module, call", [
    (trainer, lambda tmp: trainer.train(None, tmp, tmp / "run")),
    (method_train, lambda tmp: method_train.train_method("standard", None)),
    (runner, lambda tmp: runner.BenchmarkRunner.run(None)),
    (embedding, lambda tmp: embedding.embed_clouds([torch.nn.Identity()], torch.zeros(1, 4, 3))),
])
def test_every_entry_point_prepares_cpu_math_first(module, call, monkeypatch, tmp_path) -> None:
    import ualpr.reproducibility

    monkeypatch.setattr(module, "prepare_cpu_math", _refuse, raising=False)
    monkeypatch.setattr(ualpr.reproducibility, "prepare_cpu_math", _refuse)
    with pytest.raises(_Called):
        call(tmp_path)

"""The code hash: any change to ualpr's source redoes steps and misses the descriptor cache."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ualpr.benchmark.steps import StepStore
from ualpr.provenance import code_hash, tree_hash


def test_tree_hash_follows_python_sources_only(tmp_path: Path) -> None:
    (tmp_path / "pkg" / "sub").mkdir(parents=True)
    (tmp_path / "pkg" / "a.py").write_text("x = 1\n")
    (tmp_path / "pkg" / "sub" / "b.py").write_text("y = 2\n")
    first = tree_hash(tmp_path / "pkg")
    (tmp_path / "pkg" / "notes.txt").write_text("not code")
    assert tree_hash(tmp_path / "pkg") == first
    (tmp_path / "pkg" / "sub" / "b.py").write_text("y = 3\n")
    assert tree_hash(tmp_path / "pkg") != first
    (tmp_path / "pkg" / "sub" / "b.py").write_text("y = 2\n")
    (tmp_path / "pkg" / "sub" / "b.py").rename(tmp_path / "pkg" / "c.py")  # same bytes, moved
    assert tree_hash(tmp_path / "pkg") != first
    assert len(code_hash()) == 16 and code_hash() == code_hash()


def test_a_step_is_redone_after_a_code_change(tmp_path: Path, monkeypatch) -> None:
    store = StepStore(tmp_path)
    calls = []
    monkeypatch.setattr("ualpr.benchmark.steps.code_hash", lambda: "old")
    store.run("s", {"x": 1}, lambda: calls.append(1), log=lambda _: None)
    store.run("s", {"x": 1}, lambda: calls.append(2), log=lambda _: None)
    assert calls == [1]  # same inputs, same code: skipped
    monkeypatch.setattr("ualpr.benchmark.steps.code_hash", lambda: "new")
    store.run("s", {"x": 1}, lambda: calls.append(3), log=lambda _: None)
    assert calls == [1, 3]
    assert store.record("s") is not None


def test_descriptor_cache_is_keyed_by_the_code(tmp_path: Path, monkeypatch) -> None:
    from ualpr.data.formats import write_pointnetvlad_bin
    from ualpr.methods.embedding import embed_paths

    class Net(torch.nn.Module):
        calls = 0

        def __init__(self) -> None:
            super().__init__()
            self.w = torch.nn.Parameter(torch.ones(3, 4))

        def forward(self, clouds: torch.Tensor) -> torch.Tensor:
            Net.calls += 1
            return clouds.mean(dim=1) @ self.w

    paths = ["r/0.bin", "r/1.bin"]
    rng = np.random.default_rng(0)
    for p in paths:
        write_pointnetvlad_bin(tmp_path / "data" / p, rng.uniform(-1, 1, (4096, 3)))
    net = Net()
    monkeypatch.setattr("ualpr.provenance.code_hash", lambda: "aaaa")
    embed_paths([net], tmp_path / "data", paths, cache_dir=tmp_path / "cache")
    embed_paths([net], tmp_path / "data", paths, cache_dir=tmp_path / "cache")
    assert Net.calls == 1
    monkeypatch.setattr("ualpr.provenance.code_hash", lambda: "bbbb")
    embed_paths([net], tmp_path / "data", paths, cache_dir=tmp_path / "cache")
    assert Net.calls == 2

"""Shared preparation gives the one-by-one descriptors; the cache runs no network twice."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from methods_toy import TinyNet, clouds

from ualpr.data.formats import write_pointnetvlad_bin
from ualpr.methods.embedding import (
    embed_clouds,
    embed_one_by_one,
    embed_paths,
    module_fingerprint,
)
from ualpr.methods.ppe import PPEHead, PPENetwork


def test_shared_prepared_members_equal_members_one_by_one() -> None:
    members = [TinyNet(seed=s) for s in range(3)]
    x = clouds(5)
    shared = embed_clouds(members, x, batch_size=2)
    alone = embed_one_by_one(members, x, batch_size=2)
    assert shared.mean.shape == (3, 5, 16)
    torch.testing.assert_close(shared.mean, alone.mean, rtol=0, atol=0)
    assert members[0].prepare_calls == 3 + 3  # shared: once per batch; alone: once per batch
    assert members[1].prepare_calls == 3  # only its own reference run prepared for it


def test_shared_dropout_passes_equal_one_by_one() -> None:
    members = [TinyNet(p=0.5, seed=s) for s in range(2)]
    x = clouds(4)
    kw = dict(passes=3, stochastic=True, seed=7, batch_size=3)
    shared = embed_clouds(members, x, **kw)
    alone = embed_one_by_one(members, x, **kw)
    torch.testing.assert_close(shared.mean, alone.mean, rtol=0, atol=0)
    # shared: 2 batches, each prepared once for 2 members x 3 passes; alone: once per forward
    assert members[0].prepare_calls == 2 + 2 * 3


def test_probabilistic_members_share_with_their_backbone() -> None:
    base = TinyNet()
    ppe = PPENetwork(base, PPEHead(16, 8)).eval()
    other = TinyNet(seed=1)
    e = embed_clouds([ppe], clouds(3))
    assert e.variance is not None and e.variance.shape == e.mean.shape
    embed_clouds([base, other], clouds(3))
    assert base.prepare_calls == 2  # one batch each call: prepared once for both members


def _write_set(root: Path, n: int) -> list[str]:
    rng = np.random.default_rng(0)
    paths = []
    for i in range(n):
        rel = f"run/pointcloud_20m/{i}.bin"
        write_pointnetvlad_bin(root / rel, rng.uniform(-1, 1, (4096, 3)))
        paths.append(rel)
    return paths


def test_cache_reuses_descriptors_per_checkpoint(tmp_path: Path) -> None:
    paths = _write_set(tmp_path / "data", 3)
    a, b = TinyNet(seed=0), TinyNet(seed=1)
    first = embed_paths([a], tmp_path / "data", paths, cache_dir=tmp_path / "cache")
    assert a.forward_calls == 1  # one batch of three
    both = embed_paths([a, b], tmp_path / "data", paths, cache_dir=tmp_path / "cache")
    assert a.forward_calls == 1 and b.forward_calls == 1  # `a` came from the cache
    torch.testing.assert_close(both.mean[0], first.mean[0], rtol=0, atol=0)
    with torch.no_grad():
        a.out.bias.add_(1.0)  # new weights: a new checkpoint hash, so it runs again
    embed_paths([a], tmp_path / "data", paths, cache_dir=tmp_path / "cache")
    assert a.forward_calls == 2
    assert len(list((tmp_path / "cache").glob("*/*.npz"))) == 3


def test_a_corrupt_cache_file_is_recomputed_not_a_traceback(tmp_path: Path) -> None:
    paths = _write_set(tmp_path / "data", 3)
    net = TinyNet(seed=0)
    first = embed_paths([net], tmp_path / "data", paths, cache_dir=tmp_path / "cache")
    (cached,) = (tmp_path / "cache").glob("*/*.npz")
    cached.write_bytes(cached.read_bytes()[:40])  # truncated, as a stranger's copy might be
    again = embed_paths([net], tmp_path / "data", paths, cache_dir=tmp_path / "cache")
    assert net.forward_calls == 2
    torch.testing.assert_close(again.mean, first.mean, rtol=0, atol=0)


def test_fingerprint_changes_with_weights_not_with_mode() -> None:
    net = TinyNet()
    fp = module_fingerprint(net)
    net.train()
    assert module_fingerprint(net) == fp
    with torch.no_grad():
        net.lin.weight[0, 0] += 1
    assert module_fingerprint(net) != fp

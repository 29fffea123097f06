"""Scan Context: its images, its best-shift distance against a brute-force loop, yaw
invariance, the narrow-field-of-view rule, and evaluation without a trained run."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from ualpr.methods import method_class
from ualpr.methods.evaluate import load_method
from ualpr.methods.scancontext import (
    ScanContext,
    ScanContextOptions,
    ring_keys,
    scan_context,
    scan_context_distance,
)


def _brute_distance(q: np.ndarray, d: np.ndarray) -> float:
    """min over shifts of the mean column distance; one-sided empty columns count 1."""
    rings, sectors = q.shape
    best = math.inf
    for shift in range(sectors):
        total, count = 0.0, 0
        for j in range(sectors):
            a, b = q[:, j], d[:, (j + shift) % sectors]
            na, nb = np.linalg.norm(a), np.linalg.norm(b)
            if na == 0 and nb == 0:
                continue
            count += 1
            total += 1.0 if na == 0 or nb == 0 else 1.0 - float(a @ b) / (na * nb)
        best = min(best, total / count if count else 1.0)
    return best


def _cloud(seed: int, n: int = 2000, fov_deg: float = 360.0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    r = torch.rand(n, generator=g) * 0.95
    a = torch.rand(n, generator=g) * math.radians(fov_deg)
    z = torch.sin(3 * a) * 0.3 + r * 0.5 + torch.rand(n, generator=g) * 0.05 - 0.5
    return torch.stack([r * torch.cos(a), r * torch.sin(a), z], dim=1)


def test_the_image_is_the_max_height_per_polar_bin() -> None:
    cloud = torch.tensor([[[0.05, 0.0, -0.5], [0.06, 0.001, 0.2], [0.0, 0.5, 0.0],
                           [2.0, 0.0, 0.3]]])
    image = scan_context(cloud, rings=10, sectors=4, max_radius=1.0)[0]
    assert image[0, 0] == pytest.approx(1.2)  # max(z + 1) of the two points in ring 0
    assert image[5, 1] == pytest.approx(1.0)  # 90 degrees, r = 0.5
    assert image[9, 0] == pytest.approx(1.3)  # beyond max_radius: the outer ring
    assert int((image > 0).sum()) == 3
    assert torch.equal(ring_keys(image[None])[0], (image > 0).float().mean(dim=1))


def test_the_distance_equals_a_loop_over_every_shift() -> None:
    g = torch.Generator().manual_seed(0)
    q = torch.rand(3, 5, 12, generator=g) * (torch.rand(3, 5, 12, generator=g) > 0.4)
    d = torch.rand(3, 4, 5, 12, generator=g) * (torch.rand(3, 4, 5, 12, generator=g) > 0.4)
    q[0, :, 3:] = 0  # a narrow field of view
    d[1, 2] = 0  # an empty candidate
    got = scan_context_distance(q, d)
    for i in range(3):
        for c in range(4):
            want = _brute_distance(q[i].double().numpy(), d[i, c].double().numpy())
            assert float(got[i, c]) == pytest.approx(want, abs=1e-9)


def test_a_rotated_scan_matches_itself_and_a_narrow_view_does_not_degenerate() -> None:
    opts = ScanContextOptions(rings=20, sectors=60)
    method = ScanContext(opts)
    base = _cloud(1)
    angle = math.radians(6 * 17)  # a whole number of sectors
    rot = torch.tensor([[math.cos(angle), -math.sin(angle), 0], [math.sin(angle),
                        math.cos(angle), 0], [0, 0, 1.0]])
    clouds = torch.stack([base, _cloud(2), base @ rot.T, _cloud(3)])
    emb = method.embed(clouds)
    found = method.match(emb.select([2]), emb.select([0, 1, 3]), 3)
    assert found.indices[0, 0] == 0 and float(found.uncertainty[0]) < 0.05
    # a 70-degree view of one place against a full view of another: its 290 empty degrees are
    # mismatches, not free matches, so the distance stays high
    narrow = method.embed(_cloud(4, fov_deg=70))
    other = method.embed(_cloud(5))
    assert float(method.match(narrow, other, 1).uncertainty[0]) > 0.7


def test_preselection_by_ring_keys_and_evaluation_without_runs(tmp_path: Path) -> None:
    clouds = torch.stack([_cloud(s) for s in range(30)])
    exact = ScanContext(ScanContextOptions(candidates=0))
    pre = ScanContext(ScanContextOptions(candidates=30))
    emb = exact.embed(clouds)
    a = exact.match(emb.select(list(range(5))), emb.select(list(range(5, 30))), 4)
    b = pre.match(emb.select(list(range(5))), emb.select(list(range(5, 30))), 4)
    assert torch.equal(a.indices, b.indices) and torch.allclose(a.uncertainty, b.uncertainty)
    assert torch.equal(a.uncertainty, -a.scores[:, 0])
    assert isinstance(load_method("scancontext", []), ScanContext)
    assert method_class("scancontext").train_runs.__func__  # nothing to train: returns []
    with pytest.raises(Exception, match="--runs"):
        load_method("standard", [])

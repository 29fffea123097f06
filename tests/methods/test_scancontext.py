"""Scan Context: its images, its best-shift distance against a brute-force loop, yaw
invariance, the narrow-field-of-view rule, and evaluation without a trained run."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from ualpr.errors import UalprError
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
    # its best shift says how the candidate turns into the query: p_query = Rz(angle) p_cand
    turn = (float(found.yaw[0, 0]) - angle + math.pi) % (2 * math.pi) - math.pi
    assert abs(turn) < 1e-9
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


def _metres_image(points: np.ndarray, height_m: float, reach_m: float = 80.0,
                  rings: int = 20, sectors: int = 60) -> np.ndarray:
    """The paper's Scan Context of a raw scan, in metres, by a loop: per polar bin around the
    sensor (of the points within range `reach_m`) the maximum height above the ground, 0 where
    empty."""
    image = np.zeros((rings, sectors))
    for x, y, z in points[:, :3]:
        r = math.hypot(x, y)
        if not 0.1 < math.sqrt(x * x + y * y + z * z) <= reach_m:  # the scanner's range
            continue
        ring = min(int(r / reach_m * rings), rings - 1)
        sector = min(int((math.atan2(y, x) % (2 * math.pi)) / (2 * math.pi) * sectors),
                     sectors - 1)
        image[ring, sector] = max(image[ring, sector], z + height_m)
    return image


def test_raw_scans_get_the_papers_scan_context_without_runs(tmp_path: Path) -> None:
    """On raw scans (the localizer, loop closure) Scan Context needs no run: its own recipe
    keeps every point within 80 m around the sensor, and the image is the max height above the
    ground per bin, as the paper computes it in metres (up to the common 1/80 scale, which
    the column cosines ignore)."""
    from ualpr.localize import Localizer

    rng = np.random.default_rng(0)
    n = 3000  # fewer than raw_points: every point is kept
    r, a = rng.uniform(1, 90, n), rng.uniform(-np.pi, np.pi, n)
    scan = np.stack([r * np.cos(a), r * np.sin(a), rng.uniform(-1.9, 12, n),
                     rng.uniform(0, 1, n)], axis=1)
    loc = Localizer.from_runs("scancontext", [])
    assert loc.recipe.normalisation == "sensor-origin" and loc.recipe.submap.ground == "none"
    got = loc.embed_scan(scan).mean[0, 0].view(20, 60).numpy()
    want = _metres_image(scan, 1.9)
    np.testing.assert_array_equal(got > 0, want > 0)
    np.testing.assert_allclose(got * 80.0, want, rtol=1e-5, atol=1e-4)
    with pytest.raises(UalprError, match="no run folders given"):
        Localizer.from_runs("standard", [])


def test_loop_closure_and_a_map_bundle_with_scan_context(tmp_path: Path) -> None:
    """A simulated recording's loop closure by Scan Context finds its revisits; its map
    bundle holds no runs and loads back to the same decisions."""
    from ualpr.data.raw import read_recording
    from ualpr.data.synthetic.recordings import DriveConfig, write_recording
    from ualpr.localize import Localizer
    from ualpr.localize.session import loop_closure, protocol_evaluation

    folder = write_recording(tmp_path / "rec", "kitti", DriveConfig(laps=2.0, step_m=8.0))
    rec = read_recording("kitti", folder / "sequences" / "00")
    loc = Localizer.from_runs("scancontext", [])
    result = loop_closure(loc, rec, exclude_s=10.0, progress=False)
    evaluation = protocol_evaluation(result, loc, 10.0)
    assert evaluation.summary["num_same_direction"] > 10  # the poses' headings reach it
    assert evaluation.summary["recall@1"] > 50  # a random earlier scan: about 10%
    bundle = loc.save(tmp_path / "map")
    back = Localizer.load(bundle)
    assert back.record["runs"] == [] and len(back) == len(loc)
    np.testing.assert_array_equal(back.database.mean.numpy(), loc.database.mean.numpy())


def _street(seed: int) -> np.ndarray:
    """A benchmark-style submap of a street: in each of 24 directions three objects (the same
    layout, 5-25 m from the sensor, for every seed) of random heights (1-15 m), ground removed,
    then centred and rescaled to [-1, 1] as the benchmark does."""
    rng = np.random.default_rng(seed)
    layout = np.random.default_rng(99).uniform(5, 25, (24, 3))
    angle = rng.uniform(0, 2 * math.pi, 4096)
    sector = (angle / (2 * math.pi) * 24).astype(int)
    which = rng.integers(0, 3, 4096)
    height = rng.uniform(1, 15, (24, 3))[sector, which]
    radius = layout[sector, which]
    z = rng.uniform(0.0, 1.0, 4096) * height
    xyz = np.stack([radius * np.cos(angle), radius * np.sin(angle), z], axis=1)
    xyz -= xyz.mean(axis=0)
    return xyz / np.abs(xyz).max()


def test_benchmark_submaps_are_imaged_by_height_above_their_lowest_point(tmp_path) -> None:
    """Measured from the scale's -1, the bins of a centred submap all sit near 1 and two
    unrelated streets look alike; measured from the submap's lowest point they do not."""
    from ualpr.data.formats import write_pointnetvlad_bin

    streets = [_street(s) for s in range(2)]
    for i, xyz in enumerate(streets):
        write_pointnetvlad_bin(tmp_path / f"{i}.bin", xyz)
    method = ScanContext()
    got = method.embed_paths(tmp_path, ["0.bin", "1.bin"]).mean[0]
    clouds = torch.tensor(np.stack(streets), dtype=torch.float32)
    lowest = scan_context(clouds, floor="lowest").reshape(2, -1)
    assert torch.allclose(got, lowest, atol=1e-5)
    assert float(got.view(2, -1).min()) >= 0.0
    scale = scan_context(clouds, floor="scale")
    images = got.view(2, 20, 60)
    unrelated = float(scan_context_distance(images[:1], images[1:][None])[0, 0])
    flat = float(scan_context_distance(scale[:1], scale[1:][None])[0, 0])
    assert unrelated > 2 * flat
    # raw scans through the recipe keep z + 1, the recipe's ground plane
    assert torch.equal(method.embed(clouds).mean[0], scale.reshape(2, -1))

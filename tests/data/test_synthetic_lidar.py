"""The ray caster against closed-form answers and against casting without azimuth binning."""

from __future__ import annotations

import numpy as np
import pytest

from ualpr.data.synthetic.lidar import Lidar, LidarConfig, Pose, Scene

QUIET = LidarConfig(beams=32, columns=360, range_noise_m=0.0, dropout=0.0, dropout_far=0.0,
                    mount_height_m=2.0)


def _scan(scene: Scene, pose: Pose = Pose(0.0, 0.0, 0.0), cfg: LidarConfig = QUIET):
    return Lidar(cfg).scan(scene, pose, np.random.default_rng(0))


def test_ground_only_returns_lie_on_the_ground() -> None:
    pts, refl = _scan(Scene(ground_reflectance=0.2))
    assert len(pts) > 0
    np.testing.assert_allclose(pts[:, 2], -2.0, atol=1e-9)
    assert np.all(pts[:, :2].any(axis=1))


def test_box_in_front_is_hit_at_its_face() -> None:
    box = np.array([[10.0, 0.0, 0.0, 1.0, 3.0, 0.0, 6.0, 0.9]])  # face at x = 9
    pts, refl = _scan(Scene(boxes=box))
    front = (np.abs(np.arctan2(pts[:, 1], pts[:, 0])) < 0.2) & (pts[:, 2] > -1.9)
    assert front.sum() > 20
    np.testing.assert_allclose(pts[front, 0], 9.0, atol=1e-4)
    assert refl[front].min() > 0.8 - 0.15  # box reflectance (plus noise), not the ground's
    assert not ((pts[:, 0] > 9.01) & (np.abs(pts[:, 1]) < 2.5)).any()  # nothing seen through


def test_yawed_box_cylinder_and_sphere_ranges() -> None:
    scene = Scene(
        boxes=np.array([[0.0, 10.0, np.pi / 4, 1.0, 1.0, 0.0, 5.0, 0.5]]),
        cylinders=np.array([[-8.0, 0.0, 0.5, 0.0, 4.0, 0.5]]),
        ellipsoids=np.array([[0.0, -6.0, 2.0, 1.0, 1.0, 0.4, 0.0, 0.0]]),
    )
    pts, _ = _scan(scene)
    above = pts[pts[:, 2] > -1.95]
    cyl = above[above[:, 0] < -4]
    np.testing.assert_allclose(np.hypot(cyl[:, 0] + 8, cyl[:, 1]), 0.5, atol=1e-4)
    sph = above[above[:, 1] < -3]
    np.testing.assert_allclose(np.linalg.norm(sph - [0, -6, 0.0], axis=1), 1.0, atol=1e-4)
    box = above[above[:, 1] > 5]
    # a diamond: |x| + |y - 10| = sqrt(2) on its faces
    np.testing.assert_allclose(np.abs(box[:, 0]) + np.abs(box[:, 1] - 10), np.sqrt(2), atol=1e-4)


def test_binning_misses_nothing_against_a_brute_force_cast() -> None:
    rng = np.random.default_rng(3)
    n = 60
    scene = Scene(
        boxes=np.column_stack([rng.uniform(-30, 30, (n, 2)), rng.uniform(0, 3, n),
                               rng.uniform(0.5, 4, (n, 2)), np.zeros(n), rng.uniform(1, 12, n),
                               np.full(n, 0.5)]),
        cylinders=np.column_stack([rng.uniform(-30, 30, (n, 2)), np.full(n, 0.2), np.zeros(n),
                                   rng.uniform(1, 6, n), np.full(n, 0.5)]),
        ellipsoids=np.column_stack([rng.uniform(-30, 30, (n, 2)), rng.uniform(3, 8, n),
                                    rng.uniform(1, 3, n), rng.uniform(1, 2, n), np.full(n, 0.3),
                                    np.zeros(n), np.zeros(n)]),
    )
    lidar = Lidar(QUIET)
    pose = Pose(1.0, -2.0, 0.7, 0.01, -0.02)
    pts, _ = lidar.scan(scene, pose, np.random.default_rng(0))
    # brute force: every primitive spans every column and beam
    lidar.prune = False
    pts_all, _ = lidar.scan(scene, pose, np.random.default_rng(0))
    assert pts.shape == pts_all.shape
    np.testing.assert_allclose(pts, pts_all, atol=1e-5)


def test_water_returns_nothing_and_max_range_is_respected() -> None:
    water = np.zeros((50, 50), bool)
    water[:, :25] = True  # x < 0 is water
    scene = Scene(water=water, water_origin=(-50.0, -50.0), water_cell_m=2.0)
    near = LidarConfig(beams=32, columns=360, max_range_m=45.0, mount_height_m=2.0)
    pts, _ = _scan(scene, cfg=near)
    assert len(pts) and (pts[:, 0] > -1.0).all()
    far = LidarConfig(beams=32, columns=360, max_range_m=15.0, mount_height_m=2.0)
    pts, _ = _scan(Scene(), cfg=far)
    assert np.linalg.norm(pts, axis=1).max() <= 15.0 + 0.1


@pytest.mark.parametrize("dropout", [0.0, 0.5])
def test_dropout_removes_returns(dropout: float) -> None:
    cfg = LidarConfig(beams=32, columns=360, dropout=dropout, dropout_far=0.0)
    pts, _ = _scan(Scene(), cfg=cfg)
    full, _ = _scan(Scene())
    assert len(pts) == pytest.approx(len(full) * (1 - dropout), rel=0.05)


def test_pairs_enumerate_each_primitive_s_columns_then_beams() -> None:
    from ualpr.data.synthetic.lidar import _pair_rays

    rng = np.random.default_rng(5)
    columns, beams = 64, 16
    c0 = rng.integers(-5, columns, 40)  # spans may wrap around the first column
    ncol, b0 = rng.integers(1, 20, 40), rng.integers(0, beams - 1, 40)
    nbeam = np.minimum(rng.integers(1, 8, 40), beams - b0)
    expect = [b * columns + c % columns for c0_, nc, b0_, nb in zip(c0, ncol, b0, nbeam)
              for c in range(c0_, c0_ + nc) for b in range(b0_, b0_ + nb)]
    assert _pair_rays(c0, ncol, b0, nbeam, columns).tolist() == expect


def _clutter(rng: np.random.Generator, n: int = 80) -> Scene:
    """Boxes, poles and porous crowns all around the origin, some over it."""
    return Scene(
        boxes=np.column_stack([rng.uniform(-25, 25, (n, 2)), rng.uniform(0, 3, n),
                               rng.uniform(0.5, 4, (n, 2)), np.zeros(n), rng.uniform(1, 12, n),
                               rng.uniform(0.2, 0.8, n)]),
        cylinders=np.column_stack([rng.uniform(-25, 25, (n, 2)), np.full(n, 0.2), np.zeros(n),
                                   rng.uniform(1, 6, n), rng.uniform(0.2, 0.8, n)]),
        ellipsoids=np.column_stack([rng.uniform(-25, 25, (n, 2)), rng.uniform(3, 8, n),
                                    rng.uniform(1, 3, n), rng.uniform(1, 2, n),
                                    np.full(n, 0.3), np.full(n, 0.4), np.zeros(n)]),
    )


def _scan_and_after(lidar: Lidar, scene: Scene, pose: Pose) -> tuple[bytes, bytes, float]:
    gen = np.random.default_rng(0)
    pts, refl = lidar.scan(scene, pose, gen)
    return pts.tobytes(), refl.tobytes(), gen.random()


@pytest.mark.parametrize("chunk", [7, 10**9])
def test_casting_in_chunks_is_casting_in_one_go(monkeypatch, chunk: int) -> None:
    """Rays are tested against primitives a cache-sized chunk at a time; any chunk size gives
    the same scan to the bit and leaves the generator where one go would (foliage draws)."""
    from ualpr.data.synthetic import lidar as module

    lidar, pose = Lidar(LidarConfig(beams=16, columns=256)), Pose(1.0, -2.0, 0.7, 0.01, -0.02)
    scene = _clutter(np.random.default_rng(4))
    before = _scan_and_after(lidar, scene, pose)
    monkeypatch.setattr(module, "_CHUNK", chunk)
    assert _scan_and_after(lidar, scene, pose) == before


@pytest.mark.parametrize("yaw", [0.0, 2.9, -3.1])
def test_a_narrow_view_skips_only_what_it_cannot_see(monkeypatch, yaw: float) -> None:
    """Boxes and poles are tested only against the rays of the view (their spans cut to it,
    wrapped spans included); the scan is the same to the bit as testing them all."""
    lidar, pose = Lidar(LidarConfig(beams=16, columns=256, hfov_deg=70.0)), Pose(0, 0, yaw)
    scene = _clutter(np.random.default_rng(6))
    cut = _scan_and_after(lidar, scene, pose)
    monkeypatch.setattr(Lidar, "_in_view", lambda self, c0, ncol: (c0, ncol))
    assert _scan_and_after(lidar, scene, pose) == cut

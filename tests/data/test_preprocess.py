"""Submap preprocessing: each step on clouds whose right answer is known."""

from __future__ import annotations

import numpy as np
import pytest

from ualpr.data.preprocess import (
    SubmapConfig,
    downsample_to,
    fit_ground_ransac,
    make_submap,
    normalise_mulran,
    normalise_pointnetvlad,
    range_mask,
    remove_ground_height,
    remove_ground_ransac,
    smallest_voxel,
    voxel_downsample,
)


def _street(rng: np.random.Generator, tilt: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """A tilted ground plane 1.9 m below the sensor plus a wall; returns points, is_ground."""
    g = np.column_stack([rng.uniform(-20, 20, 6000), rng.uniform(-20, 20, 6000)])
    gz = -1.9 + np.tan(tilt) * g[:, 0] + rng.normal(0, 0.02, len(g))
    wall = np.column_stack([rng.uniform(-15, 15, 3000), np.full(3000, 6.0),
                            rng.uniform(-1.5, 8, 3000)])
    pts = np.concatenate([np.column_stack([g, gz]), wall])
    return pts, np.arange(len(pts)) < len(g)


def test_range_mask_is_open_below_closed_above() -> None:
    pts = np.array([[0.1, 0, 0], [0.2, 0, 0], [25.0, 0, 0], [25.01, 0, 0]])
    assert range_mask(pts, 0.1, 25.0).tolist() == [False, True, True, False]


@pytest.mark.parametrize("tilt", [0.0, np.deg2rad(2.0)])
def test_ransac_finds_the_ground_not_the_wall(tilt: float) -> None:
    rng = np.random.default_rng(0)
    pts, ground = _street(rng, tilt)
    plane = fit_ground_ransac(pts, rng)
    assert plane is not None and plane[2] > 0.99
    keep = remove_ground_ransac(pts, rng, 0.2)
    assert keep[ground].mean() < 0.01
    above = pts[:, 2] - (-1.9 + np.tan(tilt) * pts[:, 0])
    assert keep[~ground & (above > 0.4)].all()


def test_height_ground_removal() -> None:
    rng = np.random.default_rng(1)
    pts, ground = _street(rng)
    keep = remove_ground_height(pts, cell_m=3.0, threshold_m=0.25)
    assert keep[ground].mean() < 0.01
    assert keep[~ground].mean() > 0.8


def test_voxel_downsample_averages_points_and_features() -> None:
    pts = np.array([[0.1, 0.1, 0.1, 1.0], [0.3, 0.3, 0.3, 3.0], [1.5, 0.2, 0.2, 5.0]])
    out = voxel_downsample(pts, 1.0)
    assert out.shape == (2, 4)
    np.testing.assert_allclose(out[0], [0.2, 0.2, 0.2, 2.0])
    np.testing.assert_allclose(out[1], pts[2])


def test_downsample_to_exactly_4096_and_pads_small_clouds() -> None:
    rng = np.random.default_rng(2)
    big = rng.uniform(-25, 25, (30000, 3))
    voxel = smallest_voxel(big)
    assert len(voxel_downsample(big, voxel)) <= 4096
    assert len(voxel_downsample(big, voxel * 0.9)) > 4096  # about the smallest that fits
    assert downsample_to(big, rng).shape == (4096, 3)
    small = rng.uniform(-5, 5, (1000, 4))
    out = downsample_to(small, rng)
    assert out.shape == (4096, 4)
    # padding repeats existing points only
    assert len(np.unique(out, axis=0)) <= 1000


def test_normalisations() -> None:
    rng = np.random.default_rng(3)
    pts = rng.uniform(-20, 30, (4096, 4))
    pnv = normalise_pointnetvlad(pts)
    assert pnv.shape == (4096, 3)
    assert np.abs(pnv).max() == pytest.approx(1.0)
    np.testing.assert_allclose(pnv.mean(axis=0), 0, atol=1e-12)
    mr = normalise_mulran(pts)
    np.testing.assert_allclose(mr[:, :3] * 1000 + pts[:, :3].mean(axis=0), pts[:, :3])
    np.testing.assert_array_equal(mr[:, 3], pts[:, 3])


def test_make_submap_crops_removes_ground_and_is_deterministic() -> None:
    rng = np.random.default_rng(4)
    pts, _ = _street(rng)
    pts = np.concatenate([pts, [[60.0, 0, 0]]])  # beyond the crop
    cfg = SubmapConfig(crop_m=25.0)
    a = make_submap(pts, np.random.default_rng(7), cfg)
    b = make_submap(pts, np.random.default_rng(7), cfg)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (4096, 3)
    assert np.linalg.norm(a, axis=1).max() <= 25.0
    assert a[:, 2].min() > -1.9 + 0.15

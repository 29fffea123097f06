"""Raw lidar scans to benchmark submaps, as the PointNetVLAD and MulRan pipelines make them.

Shared by `ualpr generate` (simulated scans) and `ualpr prepare` (real recordings): range limits,
ground removal, crop, voxel downsampling to at most 4096 points, padding to exactly 4096 by
resampling, then the PointNetVLAD ([-1, 1]) or the MulRan (centred, metres / 1000) scale.
Each step is a small pure function of its inputs (randomness only through a passed generator).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

POINTS = 4096


def range_mask(points: np.ndarray, min_m: float, max_m: float) -> np.ndarray:
    """Points whose distance from the sensor lies in (min_m, max_m]."""
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    r2 = x * x + y * y + z * z
    return (r2 > min_m * min_m) & (r2 <= max_m * max_m)


def fit_ground_ransac(
    points: np.ndarray, rng: np.random.Generator, threshold_m: float = 0.2,
    iterations: int = 64, sample: int = 2048, max_tilt_deg: float = 10.0,
    sensor_height_m: float | None = None,
) -> np.ndarray | None:
    """The ground plane (a, b, c, d) with unit normal pointing up, or None when none is found.

    Planes are proposed from random point triples of a subsample and must be near-horizontal (a
    wall holds as many points as the ground in a street canyon); the best one is refined by least
    squares on its inliers. With `sensor_height_m` only points below the sensor are proposed.
    """
    xyz = points[:, :3]
    cand = xyz if sensor_height_m is None else xyz[xyz[:, 2] < -0.5 * sensor_height_m]
    if len(cand) < 3:
        return None
    sub = cand[rng.choice(len(cand), size=min(sample, len(cand)), replace=False)]
    tri = sub[rng.integers(0, len(sub), (iterations, 3))]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(normal, axis=1)
    ok = norm > 1e-9
    normal[ok] /= norm[ok, None]
    normal[normal[:, 2] < 0] *= -1
    ok &= normal[:, 2] >= np.cos(np.deg2rad(max_tilt_deg))
    if not ok.any():
        return None
    normal = normal[ok]
    d = -(normal * tri[ok, 0]).sum(axis=1)
    inliers = np.abs(sub @ normal.T + d[None]) < threshold_m
    best = int(np.argmax(inliers.sum(axis=0)))
    pts = sub[inliers[:, best]]
    if len(pts) < 3:
        return np.append(normal[best], d[best])
    # least squares z = a x + b y + c on the inliers
    a_mat = np.column_stack([pts[:, 0], pts[:, 1], np.ones(len(pts))])
    coef, *_ = np.linalg.lstsq(a_mat, pts[:, 2], rcond=None)
    n = np.array([-coef[0], -coef[1], 1.0])
    scale = np.linalg.norm(n)
    return np.append(n / scale, -coef[2] / scale)


def remove_ground_ransac(
    points: np.ndarray, rng: np.random.Generator, threshold_m: float = 0.2,
    sensor_height_m: float | None = None,
) -> np.ndarray:
    """Mask of points kept: those more than `threshold_m` above the RANSAC ground plane."""
    plane = fit_ground_ransac(points, rng, threshold_m, sensor_height_m=sensor_height_m)
    if plane is None:
        return np.ones(len(points), bool)
    return points[:, :3] @ plane[:3] + plane[3] > threshold_m


def remove_ground_height(
    points: np.ndarray, cell_m: float = 3.0, threshold_m: float = 0.25,
) -> np.ndarray:
    """Mask of points kept: those more than `threshold_m` above their cell's lowest point.

    A robust alternative to a single plane on sloped or uneven ground (no randomness).
    """
    xyz = points[:, :3]
    if len(xyz) == 0:
        return np.zeros(0, bool)
    ij = np.floor(xyz[:, :2] / cell_m).astype(np.int64)
    _, cell = np.unique(ij, axis=0, return_inverse=True)
    cell = cell.ravel()
    low = np.full(cell.max() + 1, np.inf)
    np.minimum.at(low, cell, xyz[:, 2])
    return xyz[:, 2] > low[cell] + threshold_m


def voxel_keys(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """An integer key per point naming its voxel on a grid anchored at the points' minimum
    (the same grid `smallest_voxel` counts on)."""
    return _Occupancy(points).keys(voxel_m)


def voxel_downsample(points: np.ndarray, voxel_m: float,
                     occupancy: _Occupancy | None = None) -> np.ndarray:
    """Centroid of every occupied voxel (all columns averaged, features included), by key
    (`occupancy`: the cloud's grid when the caller has it already)."""
    if len(points) == 0:
        return points.copy()
    keys = (occupancy or _Occupancy(points)).keys(voxel_m)
    order = np.argsort(keys, kind="stable")
    sorted_keys = keys[order]
    starts = np.flatnonzero(np.concatenate([[True], sorted_keys[1:] != sorted_keys[:-1]]))
    counts = np.diff(np.append(starts, len(keys)))
    return np.add.reduceat(points[order], starts, axis=0) / counts[:, None]


class _Occupancy:
    """Counts occupied voxels of one cloud for many voxel sizes (shift and extent computed once)."""

    def __init__(self, points: np.ndarray) -> None:
        self.shifted = (points[:, :3] - points[:, :3].min(axis=0)).astype(np.float32)
        self.extent = self.shifted.max(axis=0).astype(np.float64)

    def keys(self, voxel_m: float) -> np.ndarray:
        dims = (self.extent / voxel_m).astype(np.int64) + 1
        q = (self.shifted * np.float32(1.0 / voxel_m)).astype(np.int64)
        np.minimum(q, dims - 1, out=q)  # float32 rounding at the far edge
        keys = (q[:, 0] * dims[1] + q[:, 1]) * dims[2] + q[:, 2]
        return keys.astype(np.int32) if dims.prod() < 2**31 else keys

    def __call__(self, voxel_m: float) -> int:
        """Occupied voxels (sorting beats `np.unique`'s hashing here by ten times)."""
        keys = np.sort(self.keys(voxel_m))
        return int(np.count_nonzero(keys[1:] != keys[:-1])) + 1 if len(keys) else 0


def smallest_voxel(points: np.ndarray, n: int = POINTS, start_voxel_m: float = 0.1,
                   occupancy: _Occupancy | None = None) -> float:
    """About the smallest voxel size (>= `start_voxel_m`) that leaves at most `n` voxels.

    Occupancy falls roughly as a power of the voxel size, so secant steps in log-log space land
    within a few percent below `n` in three or four counts; one bisection step refines a
    landing far below. (Counting is the cost: each count sorts the cloud's voxel keys.)
    """
    occupied = occupancy or _Occupancy(points)
    voxel, count = start_voxel_m, occupied(start_voxel_m)
    if count <= n:
        return voxel
    lo, slope = voxel, 2.0
    for _ in range(12):
        guess = voxel * (count / (0.98 * n)) ** (1.0 / slope)
        c2 = occupied(guess)
        if c2 < count:
            slope = float(np.clip(np.log(count / c2) / np.log(guess / voxel), 0.7, 3.0))
        voxel, count = guess, c2
        if count <= n:
            break
        lo = voxel
    else:
        while count > n:  # pathological clouds: grow until it fits
            voxel *= 1.5
            count = occupied(voxel)
    for _ in range(8):  # bisect while the landing is far below n (e.g. step-like occupancy)
        if count >= 0.9 * n:
            break
        mid = 0.5 * (lo + voxel)
        c_mid = occupied(mid)
        if c_mid <= n:
            voxel, count = mid, c_mid
        else:
            lo = mid
    return voxel


def downsample_to(
    points: np.ndarray, rng: np.random.Generator, n: int = POINTS, start_voxel_m: float = 0.1,
) -> np.ndarray:
    """Exactly `n` points: voxel-downsample (centroids) with about the smallest voxel that leaves
    at most `n`, then pad by resampling points at random (the MulRan recipe)."""
    if len(points) == 0:
        raise ValueError("cannot make a submap from an empty scan")
    grid = _Occupancy(points)  # shift and extent once, for the search and the downsampling
    out = voxel_downsample(points, smallest_voxel(points, n, start_voxel_m, grid), grid)
    if len(out) < n:
        extra = rng.choice(len(out), size=n - len(out), replace=True)
        out = np.concatenate([out, out[extra]])
    return out


def normalise_pointnetvlad(points: np.ndarray) -> np.ndarray:
    """Zero mean, scaled by the largest absolute coordinate into [-1, 1] (PointNetVLAD)."""
    xyz = points[:, :3] - points[:, :3].mean(axis=0)
    scale = np.abs(xyz).max()
    return xyz / scale if scale > 0 else xyz


def normalise_sensor_origin(points: np.ndarray, reach_m: float,
                            sensor_height_m: float) -> np.ndarray:
    """The sensor kept at the origin, metres / `reach_m`, and the ground (`sensor_height_m`
    below the sensor) at z = -1: a handcrafted descriptor's polar grid stays centred on the
    scanner and z + 1 is the height above the ground, on the [-1, 1] scale of the benchmark."""
    xyz = np.array(points[:, :3], np.float64, copy=True)
    xyz[:, 2] += sensor_height_m
    xyz /= reach_m
    xyz[:, 2] -= 1.0
    return xyz


def normalise_mulran(points: np.ndarray) -> np.ndarray:
    """Centred on the mean and in kilometres (metres / 1000), features kept (MulRan style)."""
    out = np.array(points, np.float64, copy=True)
    out[:, :3] -= out[:, :3].mean(axis=0)
    out[:, :3] /= 1000.0
    return out


@dataclass(frozen=True)
class SubmapConfig:
    """The submap recipe: range limits, ground removal, crop, and points per submap."""

    min_range_m: float = 0.1
    max_range_m: float = 80.0
    crop_m: float = 25.0
    ground: Literal["ransac", "height", "none"] = "ransac"
    ground_threshold_m: float = 0.2
    sensor_height_m: float | None = 1.9
    points: int = POINTS
    min_points: int = 64  # fewer above the ground than this: keep the ground rather than nothing


def make_submap(
    points: np.ndarray, rng: np.random.Generator, config: SubmapConfig = SubmapConfig(),
) -> np.ndarray:
    """A scan (N, 3 + features) in the sensor frame to `config.points` points, in metres.

    The MulRan recipe: keep range limits, crop, remove ground, downsample, pad. Cropping before
    the ground fit only changes which points propose planes, and keeps the fit local.
    Normalise afterwards with `normalise_pointnetvlad` or `normalise_mulran`.
    """
    # range limits and crop together (a point-wise test, so the order does not matter)
    pts = points[range_mask(points, config.min_range_m, min(config.max_range_m, config.crop_m))]
    keep = ground_mask(pts, rng, config)
    if keep.sum() >= config.min_points:
        pts = pts[keep]
    # else: an open field or empty car park; the ground is all there is, keep it
    if len(pts) == 0:
        raise ValueError("no points within the crop")
    return downsample_to(pts, rng, config.points)


def ground_mask(points: np.ndarray, rng: np.random.Generator, config: SubmapConfig) -> np.ndarray:
    """Mask of the points kept by the recipe's ground removal (`ransac`, `height` or `none`);
    the one ground step of `make_submap` and `ualpr prepare`."""
    if len(points) == 0 or config.ground == "none":
        return np.ones(len(points), bool)
    if config.ground == "ransac":
        return remove_ground_ransac(points, rng, config.ground_threshold_m,
                                    config.sensor_height_m)
    return remove_ground_height(points, threshold_m=config.ground_threshold_m)

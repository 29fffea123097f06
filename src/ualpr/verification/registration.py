"""Everything that touches the registration library, small_gicp, in one place.

small_gicp (Koide, 2024) was picked by measurement on the development recordings (2 CPU cores,
docs/localization.md): from the same initial guesses it matched Open3D's GICP and
point-to-plane ICP in how often it recovers the pose, at 3-12 times less time per
registration, keeps its kd-trees and voxel maps between calls (Open3D rebuilds them every
call), and returns the Gauss-Newton Hessian of the alignment, which becomes the closure's
information matrix. Its convention, checked in tests: `align(target, source, init)` estimates
T_target_source, and its 6 x 6 Hessian `H` is over a perturbation T exp(delta) on the right,
delta = (rotation, translation), that is in the source's frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ualpr.errors import UalprError


def _library() -> Any:
    try:
        import small_gicp
    except ImportError:  # a core dependency; reachable only in a broken install
        raise UalprError("geometric verification needs the small_gicp package "
                         "(pip install small-gicp)") from None
    return small_gicp


@dataclass
class Cloud:
    """A voxel-downsampled cloud with per-point covariances and its kd-tree (the source side
    of VGICP, and the neighbours of the overlap test)."""

    points: Any  # small_gicp.PointCloud
    tree: Any  # small_gicp.KdTree
    voxel_m: float

    def xyz(self) -> np.ndarray:
        return np.asarray(self.points.points())[:, :3]

    def voxel_map(self) -> Any:
        """The Gaussian voxel map of the cloud: the target side of VGICP (a query's)."""
        voxels = _library().GaussianVoxelMap(self.voxel_m)
        voxels.insert(self.points)
        return voxels

    def __len__(self) -> int:
        return int(self.points.size())


def prepare_cloud(xyz: np.ndarray, voxel_m: float, neighbors: int,
                  max_points: int | None = None) -> Cloud:
    """Downsample (N, 3) points to `voxel_m` voxels, estimate covariances from `neighbors`
    points and build the kd-tree: once per scan, reused by every pair it takes part in. Past
    `max_points` voxels the cloud is thinned evenly first (a dense 360-degree scan): each
    point costs about 225 bytes and a registration's time grows with them."""
    lib = _library()
    points, tree = lib.preprocess_points(np.ascontiguousarray(xyz, np.float64), voxel_m,
                                         neighbors, 1)
    if max_points is not None and points.size() > max_points:
        kept = np.asarray(points.points())[:, :3]
        kept = kept[np.linspace(0, len(kept) - 1, max_points).astype(np.int64)]
        points, tree = lib.preprocess_points(np.ascontiguousarray(kept), voxel_m, neighbors, 1)
    return Cloud(points, tree, voxel_m)


@dataclass(frozen=True)
class Alignment:
    """One registration: T_target_source (4, 4), its Hessian (6, 6; rotation then translation,
    in the source's frame) and the inliers it ended with."""

    transform: np.ndarray
    hessian: np.ndarray
    inliers: int
    iterations: int
    converged: bool


def align(target_voxels: Any, source: Cloud, init: np.ndarray, max_distance_m: float,
          iterations: int) -> Alignment:
    """VGICP of `source` onto a target's voxel map (`Cloud.voxel_map`) from `init`
    (T_target_source), one thread: on two shared cores the parallel mode was slower."""
    lib = _library()
    r = lib.align(target_voxels, source.points, init_T_target_source=np.asarray(init, np.float64),
                  max_correspondence_distance=max_distance_m, num_threads=1,
                  max_iterations=iterations)
    return Alignment(np.asarray(r.T_target_source, np.float64), np.asarray(r.H, np.float64),
                     int(r.num_inliers), int(r.iterations), bool(r.converged))


def nearest_squared(tree: Any, xyz: np.ndarray) -> np.ndarray:
    """The squared distance from each of `xyz` (N, 3) to its nearest point in `tree`."""
    _, sq = tree.batch_nearest_neighbor_search(np.ascontiguousarray(xyz, np.float64), 1)
    return np.asarray(sq, np.float64)

"""What verification keeps of one scan, made once when the scan arrives: it serves the scan's
turn as a query and every later turn as a candidate."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ualpr.verification.bev import BirdsEye, yaw_rotation
from ualpr.verification.options import VerifyOptions
from ualpr.verification.registration import Cloud, prepare_cloud


def tilt_of(world_from_body: np.ndarray) -> np.ndarray:
    """The roll and pitch of a rotation (3, 3) as a rotation, its yaw removed:
    R = Rz(yaw) @ tilt. What gravity (an IMU, the odometry) says of a scan; levelling with it
    never reads the heading."""
    r = np.asarray(world_from_body, np.float64)[:3, :3]
    return yaw_rotation(-math.atan2(r[1, 0], r[0, 0])) @ r


@dataclass
class ScanGeometry:
    """A scan levelled with gravity (`level`: levelled = level @ body; identity when gravity
    is unknown), as two small_gicp clouds (coarse and fine voxels), a sample of the fine points
    for the overlap test, and its bird's-eye view."""

    level: np.ndarray
    coarse: Cloud
    fine: Cloud
    sample: np.ndarray  # (n, 3) evenly strided fine points, levelled frame
    birdseye: BirdsEye
    _voxels: dict[str, Any] = field(default_factory=dict)

    def voxel_map(self, which: str) -> Any:
        """The query side of VGICP at "coarse" or "fine" voxels, made on first use."""
        if which not in self._voxels:
            self._voxels[which] = getattr(self, which).voxel_map()
        return self._voxels[which]

    def forget_query_role(self) -> None:
        """Drop what only a query needs (voxel maps, turned images, the image's points): a map
        of thousands of scans keeps only what candidates need."""
        self._voxels.clear()
        self.birdseye.forget_turned()


def scan_geometry(points: np.ndarray, options: VerifyOptions,
                  gravity: np.ndarray | None = None) -> ScanGeometry:
    """The verification geometry of one raw scan (N, 3+) in metres in its own frame.
    `gravity`: its world-from-body rotation (3, 3) or tilt, of which only roll and pitch are
    used (`tilt_of`), when `options.level`; None: left as it is (a wheeled robot is level)."""
    xyz = np.asarray(points, np.float64)[:, :3]
    xyz = xyz[np.isfinite(xyz).all(axis=1)]
    r2 = np.einsum("ij,ij->i", xyz, xyz)
    xyz = xyz[(r2 > options.min_range_m ** 2) & (r2 < options.max_range_m ** 2)]
    if len(xyz) > options.max_points:
        xyz = xyz[np.linspace(0, len(xyz) - 1, options.max_points).astype(np.int64)]
    level = tilt_of(gravity) if options.level and gravity is not None else np.eye(3)
    xyz = xyz @ level.T
    fine = prepare_cloud(xyz, options.fine_voxel_m, options.neighbors, options.max_fine_points)
    coarse = prepare_cloud(xyz, options.coarse_voxel_m, options.neighbors,
                           options.max_coarse_points)
    sample = fine.xyz()
    if len(sample) > options.overlap_points:
        sample = sample[np.linspace(0, len(sample) - 1, options.overlap_points).astype(np.int64)]
    ground = float(np.percentile(xyz[:, 2], 5)) if len(xyz) else 0.0
    above = xyz[xyz[:, 2] > ground + options.bev_ground_clear_m][:, :2]
    return ScanGeometry(level, coarse, fine, np.ascontiguousarray(sample),
                        BirdsEye.of(above, options))

"""Simulated raw recordings in the KITTI, MulRan and generic layouts (`ualpr generate
--recording`).

A demo input for `ualpr prepare` and loop closure on raw scans (try the pipeline before pointing
it at a real robot's data) and the ground truth their tests check against: a platform drives
laps of a loop road through a block of buildings and poles, the world generator's lidar
(`ualpr.data.synthetic.lidar`) scans it, and the scans and poses are written exactly as each
dataset lays them out. Drives are generators, so a long recording never sits in memory.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ualpr.data.raw import quaternion_from_rotation
from ualpr.data.synthetic.lidar import Lidar, LidarConfig, Pose, Scene

# KITTI's velodyne-to-camera transform (sequence 00's calibration, rounded): x right, y down,
# z forward for the camera; x forward, y left, z up for the lidar.
KITTI_TR = np.array([
    [0.0, -1.0, 0.0, -0.004],
    [0.0, 0.0, -1.0, -0.076],
    [1.0, 0.0, 0.0, -0.272],
    [0.0, 0.0, 0.0, 1.0],
])


@dataclass(frozen=True)
class DriveConfig:
    """A drive of `laps` around a circular road of `radius_m`, one scan every `step_m`."""

    radius_m: float = 40.0
    laps: float = 2.0
    step_m: float = 5.0
    speed_mps: float = 5.0
    lane_offset_m: float = 0.0  # to the left of the centre line
    start_angle: float = 0.0  # where on the loop the drive starts (rad)
    origin: tuple[float, float] = (0.0, 0.0)  # world (easting, northing) of the loop's centre
    start_time_s: float = 0.0
    mount_height_m: float = 1.9


def loop_scene(radius_m: float = 40.0, seed: int = 0, count: int = 60) -> Scene:
    """Buildings on both sides of a circular road of `radius_m` (centred at the origin) and poles
    along it: enough structure that every stretch of road looks different."""
    rng = np.random.default_rng(seed)
    boxes = []
    for side in (-1.0, 1.0):
        angles = np.sort(rng.uniform(0, 2 * np.pi, count // 2))
        for a in angles:
            depth = rng.uniform(4, 12)
            r = radius_m + side * (7 + depth / 2 + rng.uniform(0, 4))
            boxes.append([r * np.cos(a), r * np.sin(a), a + rng.uniform(-0.3, 0.3),
                          rng.uniform(2, 7), depth / 2, 0.0, rng.uniform(3, 15),
                          rng.uniform(0.2, 0.8)])
    poles = []
    for a in rng.uniform(0, 2 * np.pi, count // 3):
        r = radius_m + rng.choice([-5.0, 5.0])
        poles.append([r * np.cos(a), r * np.sin(a), 0.15, 0.0, rng.uniform(4, 8), 0.5])
    return Scene(boxes=np.array(boxes, np.float64), cylinders=np.array(poles, np.float64))


def drive_poses(cfg: DriveConfig) -> tuple[np.ndarray, np.ndarray]:
    """(n,) timestamps (s) and (n, 4, 4) sensor-to-world poses of the drive, in the scene frame
    shifted by `cfg.origin` (x = easting, y = northing, z up, sensor at mount height)."""
    n = int(np.floor(cfg.laps * 2 * np.pi * cfg.radius_m / cfg.step_m)) + 1
    arc = np.arange(n) * cfg.step_m
    angle = cfg.start_angle + arc / cfg.radius_m  # counter-clockwise
    r = cfg.radius_m - cfg.lane_offset_m
    poses = np.tile(np.eye(4), (n, 1, 1))
    yaw = angle + np.pi / 2
    poses[:, 0, 0], poses[:, 0, 1] = np.cos(yaw), -np.sin(yaw)
    poses[:, 1, 0], poses[:, 1, 1] = np.sin(yaw), np.cos(yaw)
    poses[:, 0, 3] = cfg.origin[0] + r * np.cos(angle)
    poses[:, 1, 3] = cfg.origin[1] + r * np.sin(angle)
    poses[:, 2, 3] = cfg.mount_height_m
    return cfg.start_time_s + arc / cfg.speed_mps, poses


def simulate_drive(
    cfg: DriveConfig, lidar: LidarConfig | None = None, scene: Scene | None = None, seed: int = 0,
) -> Iterator[tuple[float, np.ndarray, np.ndarray]]:
    """(timestamp s, 4 x 4 pose, (N, 4) float32 x, y, z, intensity in the sensor frame) per scan."""
    lidar = lidar or LidarConfig(beams=32, columns=512, mount_height_m=cfg.mount_height_m)
    sensor = Lidar(lidar)
    scene = scene if scene is not None else loop_scene(cfg.radius_m)
    rng = np.random.default_rng(seed)
    times, poses = drive_poses(cfg)
    for t, pose in zip(times, poses):
        yaw = float(np.arctan2(pose[1, 0], pose[0, 0]))
        local = Pose(pose[0, 3] - cfg.origin[0], pose[1, 3] - cfg.origin[1], yaw)
        xyz, refl = sensor.scan(scene, local, rng)
        yield float(t), pose, np.column_stack([xyz, refl]).astype(np.float32)


# --------------------------------------------------------------------------- writers
def write_bin(path: Path, points: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.asarray(points, "<f4").reshape(-1, 4).tofile(path)


def write_pcd(path: Path, points: np.ndarray, binary: bool = True) -> None:
    """A PCD v0.7 file with fields x y z intensity (float32), ascii or binary."""
    pts = np.asarray(points, np.float32).reshape(-1, 4)
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z intensity\n"
        "SIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
        f"WIDTH {len(pts)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(pts)}\n"
        f"DATA {'binary' if binary else 'ascii'}\n"
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        if binary:
            f.write(pts.astype("<f4").tobytes())
        else:
            f.write("\n".join(" ".join(f"{v:.6g}" for v in row) for row in pts).encode())
            f.write(b"\n")


def _row12(pose: np.ndarray) -> str:
    return " ".join(f"{v:.9e}" for v in pose[:3, :4].ravel())


def write_kitti(root: Path, sequence: str,
                drive: Iterator[tuple[float, np.ndarray, np.ndarray]],
                tr: np.ndarray = KITTI_TR) -> Path:
    """`root/sequences/<sequence>/` with velodyne/, times.txt, calib.txt (Tr) and poses.txt in
    KITTI's convention: camera-0 poses relative to the first frame, `Tr @ W0^-1 W_k @ Tr^-1`."""
    seq = Path(root) / "sequences" / sequence
    times, rows = [], []
    first = None
    tr_inv = np.linalg.inv(tr)
    for k, (t, pose, pts) in enumerate(drive):
        write_bin(seq / "velodyne" / f"{k:06d}.bin", pts)
        first = np.linalg.inv(pose) if first is None else first
        times.append(repr(float(t)))
        rows.append(_row12(tr @ first @ pose @ tr_inv))
    eye = " ".join(f"{v:.6e}" for v in np.eye(4)[:3].ravel())
    (seq / "calib.txt").write_text("".join(f"P{i}: {eye}\n" for i in range(4))
                                   + f"Tr: {_row12(tr)}\n")
    (seq / "times.txt").write_text("\n".join(times) + "\n")
    (seq / "poses.txt").write_text("\n".join(rows) + "\n")
    return seq


def write_mulran(root: Path, run: str,
                 drive: Iterator[tuple[float, np.ndarray, np.ndarray]],
                 pose_offset_s: float = 0.0) -> Path:
    """`root/<run>/Ouster/<ns>.bin` and `scan_poses.csv` (ns, 12 values), pose clock shifted
    by `pose_offset_s` (real pose and scan clocks rarely agree)."""
    folder = Path(root) / run
    rows = []
    for t, pose, pts in drive:
        ns = int(round(t * 1e9))
        write_bin(folder / "Ouster" / f"{ns}.bin", pts)
        rows.append(f"{int(round((t + pose_offset_s) * 1e9))},"
                    + ",".join(f"{v:.9f}" for v in pose[:3, :4].ravel()))
    (folder / "scan_poses.csv").write_text("\n".join(rows) + "\n")
    return folder


def write_generic(root: Path, name: str,
                  drive: Iterator[tuple[float, np.ndarray, np.ndarray]],
                  suffix: str = ".bin", pose_layout: str = "quat") -> Path:
    """`root/<name>/scans/<k>.<bin|npy|pcd>` plus `poses.csv` with a header:
    `timestamp,x,y,z,qx,qy,qz,qw` (`pose_layout='quat'`) or timestamp + 12 values ('matrix')."""
    folder = Path(root) / name
    if pose_layout == "quat":
        lines = ["timestamp,x,y,z,qx,qy,qz,qw"]
    else:
        lines = ["timestamp," + ",".join(f"r{i}{j}" for i in range(3) for j in range(4))]
    for k, (t, pose, pts) in enumerate(drive):
        path = folder / "scans" / f"{k:06d}{suffix}"
        if suffix == ".bin":
            write_bin(path, pts)
        elif suffix == ".npy":
            path.parent.mkdir(parents=True, exist_ok=True)
            np.save(path, pts)
        elif suffix in (".pcd", ".ascii.pcd"):
            write_pcd(path.with_name(f"{k:06d}.pcd"), pts, binary=suffix == ".pcd")
        else:
            raise ValueError(f"unknown scan suffix {suffix!r}")
        if pose_layout == "quat":
            q = quaternion_from_rotation(pose[:3, :3])
            values = [*pose[:3, 3], *q]
        else:
            values = list(pose[:3, :4].ravel())
        lines.append(f"{t:.9f}," + ",".join(f"{v:.9f}" for v in values))
    (folder / "poses.csv").write_text("\n".join(lines) + "\n")
    return folder


LAYOUTS = ("kitti", "mulran", "generic")


def write_recording(out: Path, layout: str, cfg: DriveConfig = DriveConfig(), seed: int = 0,
                    name: str = "loop") -> Path:
    """One simulated drive written in `layout` under `out`; returns the recording's folder
    (what `ualpr prepare <layout> --input` reads)."""
    if layout not in LAYOUTS:
        raise ValueError(f"unknown layout {layout!r}: use one of {', '.join(LAYOUTS)}")
    drive = simulate_drive(cfg, seed=seed)
    if layout == "kitti":
        write_kitti(Path(out), "00", drive)
        return Path(out)
    if layout == "mulran":
        return write_mulran(Path(out), name, drive).parent
    return write_generic(Path(out), name, drive)

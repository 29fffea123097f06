"""Simulated raw recordings in the KITTI, MulRan and generic layouts (`ualpr generate
--recording`).

A demo input for `ualpr prepare` and loop closure on raw scans (try the pipeline before pointing
it at a real robot's data) and the ground truth their tests check against. The `loop` route
drives laps of a loop road through a block of buildings and poles; `out-and-back` and
`figure-eight` (`routes.py`) drive kilometres through a world of a style (`styles.py`), so
places look different along the way and revisits come in reverse and the same way. The world
generator's lidar (`ualpr.data.synthetic.lidar`) scans it, with a sensor preset if asked, and the
scans and poses are written exactly as each dataset lays them out. Drives are generators, so a
long recording never sits in memory.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ualpr.data.raw import quaternion_from_rotation
from ualpr.data.synthetic import routes
from ualpr.data.synthetic.config import SENSOR_PRESETS, SensorSpec
from ualpr.data.synthetic.lidar import Lidar, LidarConfig, Pose, Scene
from ualpr.data.synthetic.plan import env_key, seed_for
from ualpr.data.synthetic.styles import STREETS, STYLES, build_world
from ualpr.errors import ConfigError

# KITTI's velodyne-to-camera transform (sequence 00's calibration, rounded): x right, y down,
# z forward for the camera; x forward, y left, z up for the lidar.
KITTI_TR = np.array([
    [0.0, -1.0, 0.0, -0.004],
    [0.0, 0.0, -1.0, -0.076],
    [1.0, 0.0, 0.0, -0.272],
    [0.0, 0.0, 0.0, 1.0],
])

ROUTES = ("loop", "out-and-back", "figure-eight")
ROUTE_LENGTH_M = 2000.0  # an out-and-back's or figure-eight's length unless given
MAX_LENGTH_M = 100_000.0
MAX_SCANS = 1_000_000


@dataclass(frozen=True)
class DriveConfig:
    """A drive: `laps` around a circular road of `radius_m` (`route='loop'`), or a route of
    `routes.py` through a world of `style`; one scan every `step_m`, or `rate_hz` scans a second.

    `length_m` (None: `laps` of the loop, or `ROUTE_LENGTH_M`) is the distance driven; a
    figure-eight drives it in `laps` laps. `sensor` names a preset of `SENSOR_PRESETS` (None: a
    32-beam, 512-column lidar). Bad values raise a `ConfigError` naming the command-line option.
    """

    radius_m: float = 40.0
    laps: float = 2.0
    step_m: float = 5.0
    speed_mps: float = 5.0
    lane_offset_m: float = 0.0  # left of the loop's centre line, or of the right-hand lane
    start_angle: float = 0.0  # where on the loop the drive starts (rad)
    origin: tuple[float, float] = (0.0, 0.0)  # world (easting, northing) of the scene's origin
    start_time_s: float = 0.0
    mount_height_m: float = 1.9
    route: str = "loop"
    length_m: float | None = None
    rate_hz: float | None = None
    style: str | None = None  # default: oldtown off the loop
    sensor: str | None = None

    def __post_init__(self) -> None:
        if self.route not in ROUTES:
            raise ConfigError(f"--route {self.route!r}: use one of {', '.join(ROUTES)}")
        if self.style is not None and self.style not in STYLES:
            raise ConfigError(f"--style {self.style!r}: use one of {', '.join(STYLES)}")
        if self.style is not None and self.route == "loop":
            raise ConfigError("--style lines the out-and-back and figure-eight routes; the "
                              "loop drives its own block of buildings")
        if self.sensor is not None and self.sensor not in SENSOR_PRESETS:
            raise ConfigError(f"--sensor {self.sensor!r}: use one of {', '.join(SENSOR_PRESETS)}")
        for option, value in (("--laps", self.laps), ("--spacing-m", self.step_m),
                              ("--speed-mps", self.speed_mps), ("--length-m", self.length_m),
                              ("--rate-hz", self.rate_hz)):
            if value is not None and not (math.isfinite(value) and value > 0):
                raise ConfigError(f"{option} must be a finite number > 0, got {value!r}")
        if self.length > MAX_LENGTH_M:
            raise ConfigError(f"--length-m {self.length:g}: at most {MAX_LENGTH_M:g} m")
        if self.length / self.spacing_m >= MAX_SCANS:
            raise ConfigError(f"{self.length:g} m at a scan every {self.spacing_m:g} m would be "
                              f"{self.length / self.spacing_m:.0f} scans (at most {MAX_SCANS})")

    @property
    def spacing_m(self) -> float:
        """Metres between scans: `step_m`, or what `speed_mps` covers between two at `rate_hz`."""
        return self.step_m if self.rate_hz is None else self.speed_mps / self.rate_hz

    @property
    def length(self) -> float:
        """Metres driven."""
        if self.length_m is not None:
            return self.length_m
        return self.laps * 2 * np.pi * self.radius_m if self.route == "loop" else ROUTE_LENGTH_M


def drive_options(route: str = "loop", laps: float | None = None,
                  length_m: float | None = None, spacing_m: float | None = None,
                  rate_hz: float | None = None, speed_mps: float | None = None,
                  style: str | None = None, sensor: str | None = None) -> DriveConfig:
    """The drive `ualpr generate --recording` asks for, its defaults filled in (5 m between
    scans; 5 m/s on the loop, 10 m/s elsewhere); conflicting options are a `ConfigError`."""
    if spacing_m is not None and rate_hz is not None:
        raise ConfigError("give --spacing-m or --rate-hz, not both")
    if laps is not None and route == "out-and-back":
        raise ConfigError("--laps applies to the loop and the figure-eight, not out-and-back")
    if laps is not None and length_m is not None and route == "loop":
        raise ConfigError("give the loop's --laps or its --length-m, not both")
    return DriveConfig(
        laps=2.0 if laps is None else laps, step_m=5.0 if spacing_m is None else spacing_m,
        speed_mps=speed_mps if speed_mps is not None else 5.0 if route == "loop" else 10.0,
        route=route, length_m=length_m, rate_hz=rate_hz, style=style, sensor=sensor)


def lidar_for(cfg: DriveConfig) -> LidarConfig:
    """The drive's lidar: its preset, or the 32-beam, 512-column default, at the mount height."""
    if cfg.sensor is None:
        return LidarConfig(beams=32, columns=512, mount_height_m=cfg.mount_height_m)
    return replace(SensorSpec.model_validate(cfg.sensor).lidar_config(),
                   mount_height_m=cfg.mount_height_m)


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


def route_of(cfg: DriveConfig) -> routes.Route:
    """The roads and lane of an out-and-back or figure-eight drive; the same for every seed (a
    recording's seed changes what moves, not the place)."""
    style = cfg.style or "oldtown"
    rng = np.random.default_rng(seed_for(0, env_key("recording"), env_key(cfg.route),
                                         env_key(style)))
    if cfg.route == "out-and-back":
        return routes.out_and_back(cfg.length, STREETS[style], rng, cfg.lane_offset_m)
    return routes.figure_eight(cfg.length / cfg.laps, STREETS[style], rng, cfg.lane_offset_m)


def route_scene(cfg: DriveConfig, route: routes.Route, seed: int = 0) -> Scene:
    """The style's world lining the route's streets, and the parked cars, pedestrians and
    construction of one recording (`seed`) along them, less whatever the lane runs through."""
    style = cfg.style or "oldtown"
    size = tuple(float(v) for v in route.roads.nodes.max(axis=0) + 100.0)
    world = build_world("recording", style, seed_for(0, env_key("recording"), env_key(cfg.route),
                                                     env_key(style), 1), size, route.roads)
    scene = world.run_scene(route.streets,
                            np.random.default_rng(seed_for(seed, env_key("recording"), 2)))
    return _off_the_lane(scene, route.lane.xy)


def _off_the_lane(scene: Scene, lane: np.ndarray, margin_m: float = 1.0) -> Scene:
    """`scene` without the primitives within `margin_m` (half a car) of the lane: a car parked
    in it, or a long building whose corners the world kept off the street but not its middle.
    Crowns above 4.5 m may overhang it, as in the worlds."""
    tree = cKDTree(lane)
    b, c, e = scene.boxes, scene.cylinders, scene.ellipsoids
    keep = np.ones(len(b), bool)
    reach = np.hypot(b[:, 3], b[:, 4]) + margin_m
    for k, near in enumerate(tree.query_ball_point(b[:, :2], reach)):
        if near:
            d = lane[near] - b[k, :2]
            u, v = np.cos(b[k, 2]), np.sin(b[k, 2])
            keep[k] = not np.any((np.abs(d @ [u, v]) < b[k, 3] + margin_m)
                                 & (np.abs(d @ [-v, u]) < b[k, 4] + margin_m))
    clear_c = tree.query(c[:, :2])[0] >= c[:, 2] + margin_m
    clear_e = (tree.query(e[:, :2])[0] >= e[:, 3] + margin_m) | (e[:, 2] - e[:, 4] > 4.5)
    return Scene(b[keep], c[clear_c], e[clear_e], scene.ground_reflectance, scene.water,
                 scene.water_origin, scene.water_cell_m)


def _poses(x: np.ndarray, y: np.ndarray, yaw: np.ndarray, cfg: DriveConfig) -> np.ndarray:
    poses = np.tile(np.eye(4), (len(x), 1, 1))
    poses[:, 0, 0], poses[:, 0, 1] = np.cos(yaw), -np.sin(yaw)
    poses[:, 1, 0], poses[:, 1, 1] = np.sin(yaw), np.cos(yaw)
    poses[:, 0, 3] = cfg.origin[0] + x
    poses[:, 1, 3] = cfg.origin[1] + y
    poses[:, 2, 3] = cfg.mount_height_m
    return poses


def drive_poses(cfg: DriveConfig,
                route: routes.Route | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(n,) timestamps (s) and (n, 4, 4) sensor-to-world poses of the drive, in the scene frame
    shifted by `cfg.origin` (x = easting, y = northing, z up, sensor at mount height)."""
    n = int(np.floor(cfg.length / cfg.spacing_m)) + 1
    arc = np.arange(n) * cfg.spacing_m
    if cfg.route == "loop":
        angle = cfg.start_angle + arc / cfg.radius_m  # counter-clockwise
        r = cfg.radius_m - cfg.lane_offset_m
        poses = _poses(r * np.cos(angle), r * np.sin(angle), angle + np.pi / 2, cfg)
    else:
        route = route or route_of(cfg)
        lane = route.lane
        if route.closed:  # exactly `laps` laps (the sampled lane is a hair off the lap's length)
            lap = cfg.length / cfg.laps
            along = (arc % lap) * (lane.length_m / lap)
        else:
            along = np.minimum(arc, lane.length_m)
        poses = _poses(*lane.at(along), cfg)
    return cfg.start_time_s + arc / cfg.speed_mps, poses


def simulate_drive(
    cfg: DriveConfig, lidar: LidarConfig | None = None, scene: Scene | None = None, seed: int = 0,
) -> Iterator[tuple[float, np.ndarray, np.ndarray]]:
    """(timestamp s, 4 x 4 pose, (N, 4) float32 x, y, z, intensity in the sensor frame) per scan."""
    sensor = Lidar(lidar or lidar_for(cfg))
    route = None if cfg.route == "loop" else route_of(cfg)
    if scene is None:
        scene = loop_scene(cfg.radius_m) if route is None else route_scene(cfg, route, seed)
    rng = np.random.default_rng(seed)
    times, poses = drive_poses(cfg, route)
    for t, pose in zip(times, poses):
        yaw = float(np.arctan2(pose[1, 0], pose[0, 0]))
        local = Pose(pose[0, 3] - cfg.origin[0], pose[1, 3] - cfg.origin[1], yaw)
        xyz, refl = sensor.scan(scene, local, rng)
        points = np.empty((len(xyz), 4), np.float32)
        points[:, :3], points[:, 3] = xyz, refl
        yield float(t), pose, points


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
                    name: str | None = None) -> Path:
    """One simulated drive written in `layout` under `out` (MulRan and generic: in a folder
    `name`, default the route's); returns the recording's folder (what `ualpr prepare <layout>
    --input` reads)."""
    name = name or cfg.route
    if layout not in LAYOUTS:
        raise ValueError(f"unknown layout {layout!r}: use one of {', '.join(LAYOUTS)}")
    drive = simulate_drive(cfg, seed=seed)
    if layout == "kitti":
        write_kitti(Path(out), "00", drive)
        return Path(out)
    if layout == "mulran":
        return write_mulran(Path(out), name, drive).parent
    return write_generic(Path(out), name, drive)

"""Long simulated recordings (`ualpr generate --recording --route ...`): smooth routes with the
revisits they promise, the length and scan rate honoured, each sensor preset's view in the
scans, the default loop byte for byte as before, and the command line writing a recording the
raw readers take. Poses alone are cheap; scans are cast only with few, small ones."""

from __future__ import annotations

import hashlib
import inspect
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from ualpr.cli import build_parser, main
from ualpr.data.raw import discover_recordings, read_recording
from ualpr.data.synthetic.config import SENSOR_PRESETS, SensorSpec
from ualpr.data.synthetic.lidar import Lidar, LidarConfig, Pose
from ualpr.data.synthetic.recordings import (
    ROUTES,
    DriveConfig,
    drive_options,
    drive_poses,
    loop_scene,
    route_of,
    route_scene,
    simulate_drive,
    write_generic,
    write_kitti,
    write_mulran,
    write_recording,
)
from ualpr.data.synthetic.routes import MIN_RADIUS_M
from ualpr.data.synthetic.styles import STYLES


def _yaw(poses: np.ndarray) -> np.ndarray:
    return np.arctan2(poses[:, 1, 0], poses[:, 0, 0])


def _revisits(times: np.ndarray, poses: np.ndarray) -> tuple[int, int]:
    """(same-direction, reverse) revisits, from the poses alone: a scan revisits the nearest
    earlier scan at least 30 s older within 10 m, in reverse when their headings differ by
    more than 90 degrees."""
    xy, yaw = poses[:, :2, 3], _yaw(poses)
    same = reverse = 0
    for i, near in enumerate(cKDTree(xy).query_ball_point(xy, r=10.0)):
        older = [j for j in near if times[i] - times[j] >= 30.0]
        if older:
            j = min(older, key=lambda j: np.hypot(*(xy[i] - xy[j])))
            turned = abs(np.angle(np.exp(1j * (yaw[i] - yaw[j]))))
            reverse += turned > np.pi / 2
            same += turned <= np.pi / 2
    return same, reverse


ROUTE_CASES = [("loop", None), ("out-and-back", "oldtown"), ("out-and-back", "campus"),
               ("figure-eight", "suburb"), ("figure-eight", "riverside")]


@pytest.mark.parametrize("route,style", ROUTE_CASES)
def test_routes_are_smooth_and_revisit_the_ways_they_promise(route: str, style: str | None):
    length = None if route == "loop" else 2000.0
    times, poses = drive_poses(drive_options(route, length_m=length, spacing_m=1.0, style=style))
    step = np.diff(poses[:, :2, 3], axis=0)
    np.testing.assert_allclose(np.linalg.norm(step, axis=1), 1.0, atol=2e-3)
    # it drives forwards, turns no tighter than MIN_RADIUS_M, and its heading never jumps
    forward = np.angle(np.exp(1j * (np.arctan2(step[:, 1], step[:, 0]) - _yaw(poses)[:-1])))
    assert np.degrees(np.abs(forward)).max() < 2.0
    turn = np.abs(np.angle(np.exp(1j * np.diff(_yaw(poses)))))
    assert turn.max() <= 1.0 / MIN_RADIUS_M + 1e-6
    np.testing.assert_allclose(poses[:, 2, 3], 1.9)
    np.testing.assert_allclose(poses[:, :3, :3] @ poses[:, :3, :3].transpose(0, 2, 1),
                               np.broadcast_to(np.eye(3), (len(poses), 3, 3)), atol=1e-12)
    same, reverse = _revisits(times, poses)
    n = len(times)
    if route == "loop":  # later laps, the same way round
        assert same > 0.3 * n and reverse == 0
    elif route == "out-and-back":  # the way back, in the other lane
        assert reverse > 0.25 * n and same == 0
    else:  # the second lap the same way; each crossing in reverse
        assert same > 0.4 * n and reverse >= 20


def test_out_and_back_returns_to_its_start_in_the_other_lane():
    _, poses = drive_poses(drive_options("out-and-back", length_m=1000.0))
    start, end = poses[0, :2, 3], poses[-1, :2, 3]
    assert 1.0 < np.linalg.norm(end - start) < 6.0  # about a lane's width apart
    assert abs(np.angle(np.exp(1j * (_yaw(poses)[-1] - _yaw(poses)[0])))) > np.radians(170)


def test_length_and_rate_are_honoured():
    cfg = drive_options("out-and-back", length_m=1000.0, rate_hz=10.0, speed_mps=8.0)
    times, poses = drive_poses(cfg)
    assert len(times) == 1251  # 1000 m at 0.8 m a scan, both ends included
    np.testing.assert_allclose(np.diff(times), 0.1, atol=1e-9)
    path = np.linalg.norm(np.diff(poses[:, :2, 3], axis=0), axis=1).sum()
    assert path == pytest.approx(1000.0, abs=0.5)
    # a figure-eight of three laps is back where it started every lap
    cfg = drive_options("figure-eight", laps=3, length_m=1800.0, spacing_m=2.0)
    _, poses = drive_poses(cfg)
    assert len(poses) == 901
    np.testing.assert_allclose(poses[0], poses[300], atol=1e-6)
    np.testing.assert_allclose(poses[0], poses[900], atol=1e-6)
    # the loop: --length-m instead of --laps
    assert len(drive_poses(drive_options("loop", length_m=500.0))[0]) == 101


def test_a_long_drive_streams():
    """20,001 scans: the poses are cheap and the scans come one at a time."""
    cfg = drive_options("figure-eight", length_m=20000.0, rate_hz=10.0, sensor="vlp16")
    assert len(drive_poses(cfg)[0]) == 20001
    drive = simulate_drive(cfg)
    assert inspect.isgenerator(drive)
    t, pose, points = next(drive)
    assert t == 0.0 and points.dtype == np.float32 and points.shape[1] == 4 and len(points)


@pytest.mark.parametrize("style", STYLES)
def test_the_style_lines_the_whole_route(style: str):
    cfg = drive_options("out-and-back", length_m=1500.0, style=style)
    route = route_of(cfg)
    scene = route_scene(cfg, route)
    _, poses = drive_poses(cfg, route)
    tree = cKDTree(scene.bounds()[:, :2])
    nearby = [len(h) for h in tree.query_ball_point(poses[::4, :2, 3], r=40.0)]
    assert min(nearby) >= 5  # structure to recognise all along
    # and none of it in the lane: no box, pole or low bush within most of a metre of a pose
    lane = cKDTree(poses[:, :2, 3])
    for b in scene.boxes:
        d = poses[lane.query_ball_point(b[:2], np.hypot(b[3], b[4]) + 1.0), :2, 3] - b[:2]
        u = np.array([np.cos(b[2]), np.sin(b[2])])
        inside = (np.abs(d @ u) < b[3] + 0.9) & (np.abs(d @ [-u[1], u[0]]) < b[4] + 0.9)
        assert not inside.any(), b
    assert (lane.query(scene.cylinders[:, :2])[0] > scene.cylinders[:, 2] + 0.9).all()
    low = scene.ellipsoids[scene.ellipsoids[:, 2] - scene.ellipsoids[:, 4] < 4.5]
    assert (lane.query(low[:, :2])[0] > low[:, 3] + 0.9).all()


@pytest.mark.parametrize("name", list(SENSOR_PRESETS))
def test_each_preset_s_field_of_view_shows_in_the_scans(name: str):
    cfg = drive_options(laps=0.01, sensor=name)  # one scan on the loop
    _, _, points = next(simulate_drive(cfg))
    spec = SensorSpec.model_validate(name)
    xyz = points[:, :3].astype(np.float64)
    elevation = np.degrees(np.arcsin(xyz[:, 2] / np.linalg.norm(xyz, axis=1)))
    assert spec.vfov_deg[0] - 0.1 <= elevation.min() and elevation.max() <= spec.vfov_deg[1] + 0.1
    assert len(np.unique(np.round(elevation, 2))) >= 0.8 * spec.beams  # its beams
    azimuth = np.degrees(np.arctan2(xyz[:, 1], xyz[:, 0]))
    if spec.hfov_deg < 360:  # the Avia looks ahead over about 70 degrees only
        assert np.abs(azimuth).max() <= spec.hfov_deg / 2 + 0.2
        assert azimuth.min() < -30 and azimuth.max() > 30
    else:
        assert np.histogram(azimuth, bins=36, range=(-180, 180))[0].min() > 0


def _todays_drive(cfg: DriveConfig, seed: int):
    """`simulate_drive` of the loop as it was before routes (ualpr 1921f68), kept as the
    reference the default recording must still equal."""
    n = int(np.floor(cfg.laps * 2 * np.pi * cfg.radius_m / cfg.step_m)) + 1
    arc = np.arange(n) * cfg.step_m
    angle = cfg.start_angle + arc / cfg.radius_m
    r = cfg.radius_m - cfg.lane_offset_m
    poses = np.tile(np.eye(4), (n, 1, 1))
    yaw = angle + np.pi / 2
    poses[:, 0, 0], poses[:, 0, 1] = np.cos(yaw), -np.sin(yaw)
    poses[:, 1, 0], poses[:, 1, 1] = np.sin(yaw), np.cos(yaw)
    poses[:, 0, 3] = cfg.origin[0] + r * np.cos(angle)
    poses[:, 1, 3] = cfg.origin[1] + r * np.sin(angle)
    poses[:, 2, 3] = cfg.mount_height_m
    sensor = Lidar(LidarConfig(beams=32, columns=512, mount_height_m=cfg.mount_height_m))
    scene, rng = loop_scene(cfg.radius_m), np.random.default_rng(seed)
    for t, pose in zip(cfg.start_time_s + arc / cfg.speed_mps, poses):
        yaw_ = float(np.arctan2(pose[1, 0], pose[0, 0]))
        xyz, refl = sensor.scan(scene, Pose(pose[0, 3] - cfg.origin[0],
                                            pose[1, 3] - cfg.origin[1], yaw_), rng)
        yield float(t), pose, np.column_stack([xyz, refl]).astype(np.float32)


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


def test_the_default_loop_is_byte_for_byte_as_before(tmp_path: Path):
    assert drive_options() == DriveConfig()  # the command line's defaults are the library's
    cfg = DriveConfig(laps=0.3)
    for layout, write in (("kitti", lambda d: write_kitti(d, "00", _todays_drive(cfg, 3))),
                          ("mulran", lambda d: write_mulran(d, "loop", _todays_drive(cfg, 3))),
                          ("generic", lambda d: write_generic(d, "loop", _todays_drive(cfg, 3)))):
        write_recording(tmp_path / "now" / layout, layout, cfg, seed=3)
        write(tmp_path / "before" / layout)
        now, before = _files(tmp_path / "now" / layout), _files(tmp_path / "before" / layout)
        assert now.keys() == before.keys() and now == before, layout
    # the default recording's times and poses, hashed from the code before routes
    seq = write_recording(tmp_path / "default", "kitti") / "sequences" / "00"
    digest = {name: hashlib.sha256((seq / name).read_bytes()).hexdigest()[:16]
              for name in ("times.txt", "poses.txt", "calib.txt")}
    assert digest == {"times.txt": "70016d6a2e39703c", "poses.txt": "5002e18dbf37f090",
                      "calib.txt": "a58a26cfafdb843f"}


@pytest.mark.parametrize("layout,argv,scans", [
    ("kitti", ["--route", "out-and-back", "--length-m", "600", "--spacing-m", "40",
               "--sensor", "avia"], 16),
    ("mulran", ["--route", "figure-eight", "--length-m", "1000", "--laps", "2", "--rate-hz",
                "0.1", "--sensor", "vlp16", "--style", "campus"], 11),
])
def test_the_command_writes_a_recording_the_readers_take(tmp_path: Path, layout: str,
                                                         argv: list[str], scans: int):
    out = tmp_path / "rec"
    assert main(["generate", "--recording", layout, *argv, "--seed", "1", "--out",
                 str(out)]) == 0
    rec = read_recording(layout, discover_recordings(layout, [out])[0])
    assert len(rec) == scans
    options = dict(zip(argv[::2], argv[1::2]))
    cfg = drive_options(options["--route"], length_m=float(options["--length-m"]),
                        spacing_m=float(options.get("--spacing-m", 0)) or None,
                        rate_hz=float(options.get("--rate-hz", 0)) or None,
                        laps=float(options.get("--laps", 0)) or None,
                        style=options.get("--style"), sensor=options["--sensor"])
    times, poses = drive_poses(cfg)
    if layout == "kitti":  # KITTI's poses start at the first scan's
        np.testing.assert_allclose(rec.poses, np.linalg.inv(poses[0]) @ poses, atol=1e-6)
        np.testing.assert_allclose(rec.timestamps, times, atol=1e-6)
    else:
        np.testing.assert_allclose(rec.poses, poses, atol=1e-6)
    points = rec.load(rec.paths[scans // 2])
    assert points.shape[1] == 4 and len(points) > 100
    if options["--sensor"] == "avia":
        assert np.degrees(np.abs(np.arctan2(points[:, 1], points[:, 0]))).max() < 35.5


@pytest.mark.parametrize("argv,message", [
    (["--rate-hz", "10", "--spacing-m", "1"], "give --spacing-m or --rate-hz, not both"),
    (["--route", "out-and-back", "--laps", "3"], "--laps applies to the loop and the"),
    (["--laps", "3", "--length-m", "500"], "the loop's --laps or its --length-m, not both"),
    (["--style", "suburb"], "--style lines the out-and-back and figure-eight routes"),
    (["--route", "out-and-back", "--length-m", "200"], "too short for an out-and-back here: "
                                                       "at least"),
    (["--route", "figure-eight", "--length-m", "600"], "a figure-eight lap of 300 m is too "
                                                       "short"),
    (["--route", "figure-eight", "--length-m", "1e6"], "--length-m 1e+06: at most"),
    (["--length-m", "20000", "--spacing-m", "0.01"], "would be 2000000 scans"),
    (["--rate-hz", "0"], "--rate-hz: '0': must be > 0"),
    (["--sensor", "vlp17"], "--sensor: invalid choice: 'vlp17'"),
])
def test_bad_options_are_one_line_errors(tmp_path: Path, capsys, argv: list[str], message: str):
    assert main(["generate", "--recording", "kitti", *argv, "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "r" / "sequences").exists()


def test_the_command_offers_the_library_s_choices():
    generate = build_parser()._subparsers._group_actions[0].choices["generate"]
    choices = {a.dest: tuple(a.choices) for a in generate._actions if a.choices}
    assert choices["route"] == ROUTES and choices["style"] == STYLES
    assert choices["sensor"] == tuple(SENSOR_PRESETS)

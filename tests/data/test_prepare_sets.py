"""`prepare` end to end on simulated recordings: the sets load with the evaluation core, their
positions and revisits match the input poses, and the output is independent of the worker count,
resumable, and never silently wrong on bad input."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from scipy.spatial.distance import cdist

from ualpr.data.clouds import load_cloud
from ualpr.data.formats import read_mulran_npy
from ualpr.data.prepare import PrepareOptions, accumulation_windows, prepare, select_keyframes
from ualpr.data.raw import planar_positions
from ualpr.data.safe_pickle import safe_load
from ualpr.data.sets import load_cross_run_set, load_insession_set, load_training_set
from ualpr.data.synthetic.lidar import LidarConfig
from ualpr.data.synthetic.recordings import (
    DriveConfig,
    drive_poses,
    simulate_drive,
    write_bin,
    write_generic,
    write_kitti,
    write_mulran,
)
from ualpr.errors import DataFormatError, UalprError

LIDAR = LidarConfig(beams=16, columns=256)
LOOP = DriveConfig(radius_m=25.0, laps=2.0, step_m=5.0, speed_mps=5.0)  # 63 scans, 1 s apart
OPTS = PrepareOptions(name="loop", exclude_s=20.0, min_points=200)


@pytest.fixture(scope="module")
def kitti_seq(tmp_path_factory):
    root = tmp_path_factory.mktemp("kitti")
    return write_kitti(root, "05", simulate_drive(LOOP, LIDAR))


@pytest.fixture(scope="module")
def insession(kitti_seq, tmp_path_factory):
    out = tmp_path_factory.mktemp("out1")
    return out, prepare("kitti", [kitti_seq], out, OPTS, workers=1, progress=False)


def test_insession_round_trip(insession):
    out, summary = insession
    s = load_insession_set(out / "loop_evaluation_database.pickle")
    _, poses = drive_poses(LOOP)
    expected = planar_positions(np.linalg.inv(poses[0]) @ poses)  # KITTI: first scan's frame
    np.testing.assert_allclose(s.positions, expected, atol=1e-5)
    np.testing.assert_allclose(s.timestamps, np.arange(len(poses)) * 1.0, atol=1e-6)
    assert s.paths()[1] == "loop/Ouster/1000000000.npy"
    # revisits by brute force over the input poses (released boundary: one extra scan)
    raw = safe_load(out / "loop_evaluation_database.pickle")
    t = s.timestamps
    d = cdist(expected, expected)
    for i in range(len(t)):
        older = int((t < t[i] - 20.0).sum())
        assert raw[i]["tt"] == (older + 1 if older else -1)
        assert raw[i]["revisit"] == bool(older and (d[i, : older + 1] <= 10.0).any())
    assert summary.revisits == sum(raw[i]["revisit"] for i in raw) > 10
    assert summary.queries == sum(raw[i]["tt"] > 0 for i in raw)
    # submaps: MulRan-style 4096 x 4 on the km scale, network clouds in [-1, 1]
    sub = read_mulran_npy(out / s.paths()[0])
    assert sub.shape == (4096, 4) and np.abs(sub[:, :3]).max() < 0.025
    cloud = load_cloud(s.root, s.paths()[0])
    assert cloud.shape == (4096, 3) and np.abs(cloud).max() == pytest.approx(1.0)
    # training tuples: 10 m / 20 m
    ts = load_training_set(out / "training_queries_loop.pickle")
    assert len(ts) == len(t)
    for i, tup in ts.tuples.items():
        others = np.arange(len(t)) != i
        np.testing.assert_array_equal(tup.positives, np.flatnonzero((d[i] <= 10) & others))
        np.testing.assert_array_equal(tup.non_negatives, np.flatnonzero(d[i] <= 20))
    js = json.loads((out / "prepare_summary.json").read_text())
    assert js["runs"][0]["scans_loaded"] == len(t) and js["skipped"] == {}


def test_workers_do_not_change_output_and_resume(kitti_seq, insession, tmp_path):
    out1, _ = insession
    out2 = tmp_path / "out2"
    prepare("kitti", [kitti_seq], out2, OPTS, workers=2, progress=False)
    files = sorted(p.relative_to(out1) for p in out1.rglob("*") if p.is_file()
                   and p.name != "prepare_summary.json")
    assert files == sorted(p.relative_to(out2) for p in out2.rglob("*") if p.is_file()
                           and p.name != "prepare_summary.json")
    for f in files:
        assert (out1 / f).read_bytes() == (out2 / f).read_bytes(), f
    # resume: remove a submap and a pickle, re-run: only the missing submap is made, same bytes
    victim = out2 / "loop" / "Ouster" / "5000000000.npy"
    victim.unlink()
    (out2 / "loop_evaluation_database.pickle").unlink()
    again = prepare("kitti", [kitti_seq], out2, OPTS, workers=2, progress=False)
    submaps = [f for f in files if f.suffix == ".npy"]
    assert again.runs[0].submaps_written == 1 and again.runs[0].submaps_resumed == len(submaps) - 1
    for f in files:
        assert (out1 / f).read_bytes() == (out2 / f).read_bytes(), f
    # other options into the same folder: refused rather than mixed
    with pytest.raises(UalprError, match="other inputs or options"):
        prepare("kitti", [kitti_seq], out2, PrepareOptions(name="loop", crop_m=20.0),
                progress=False)


def test_cross_run_from_mulran_runs(tmp_path):
    origin = (355000.0, 4026000.0)
    cfgs = [DriveConfig(radius_m=25.0, laps=1.0, step_m=4.0, origin=origin,
                        start_angle=0.4 * r, lane_offset_m=1.5 * r, start_time_s=1.6e9 + 1e4 * r)
            for r in range(3)]
    for r, cfg in enumerate(cfgs):
        write_mulran(tmp_path / "raw", f"run{r}", simulate_drive(cfg, LIDAR, seed=r),
                     pose_offset_s=0.01)
    opts = PrepareOptions(protocol="cross-run", name="area", min_points=200)
    summary = prepare("mulran", [tmp_path / "raw"], tmp_path / "out", opts, workers=2,
                      progress=False)
    s = load_cross_run_set(tmp_path / "out" / "area_evaluation_database.pickle",
                           tmp_path / "out" / "area_evaluation_query.pickle")
    assert s.num_runs == 3
    for r, cfg in enumerate(cfgs):
        _, poses = drive_poses(cfg)
        xy = planar_positions(poses[select_keyframes(planar_positions(poses), 10.0)])
        got = np.array([[e.northing, e.easting] for e in s.database[r]])
        np.testing.assert_allclose(got, xy, atol=1e-6)
        assert s.database[r][0].path.startswith(f"area/run{r}/pointcloud_20m/")
    for n in range(3):
        for i, q in enumerate(s.queries[n]):
            for m in range(3):
                if m == n:
                    continue
                db = np.array([[e.northing, e.easting] for e in s.database[m]])
                d = np.hypot(*(db - [q.northing, q.easting]).T)
                np.testing.assert_array_equal(s.positives[n][i][m], np.flatnonzero(d <= 25.0))
    assert summary.revisits == summary.queries == sum(len(q) for q in s.queries)
    cloud = load_cloud(s.root, s.database[0][0].path)
    assert cloud.shape == (4096, 3) and np.abs(cloud).max() <= 1.0
    ts = load_training_set(tmp_path / "out" / "training_queries_area.pickle")
    assert len(ts) == summary.submaps


def test_keyframes_and_windows():
    xy = np.column_stack([np.zeros(11), np.arange(11.0)])
    np.testing.assert_array_equal(select_keyframes(xy, 3.0), [0, 3, 6, 9])
    np.testing.assert_array_equal(select_keyframes(xy, 0.0), np.arange(11))
    w = accumulation_windows(xy, np.array([0, 5]), 4.0)
    np.testing.assert_array_equal(w[0], [0, 1, 2])
    np.testing.assert_array_equal(w[1], [5, 3, 4, 6, 7])


def test_accumulation_merges_scans_in_the_keyframe_frame(tmp_path):
    cfg = DriveConfig(radius_m=25.0, laps=0.5, step_m=2.0)
    folder = write_generic(tmp_path, "g", simulate_drive(cfg, LIDAR))
    single = prepare("generic", [folder], tmp_path / "a", PrepareOptions(
        name="g", exclude_s=5, spacing_m=8, min_points=200), workers=1, progress=False)
    merged = prepare("generic", [folder], tmp_path / "b", PrepareOptions(
        name="g", exclude_s=5, spacing_m=8, accumulate_m=8, min_points=200), workers=1,
        progress=False)
    assert single.submaps == merged.submaps
    xy = planar_positions(drive_poses(cfg)[1])
    windows = accumulation_windows(xy, select_keyframes(xy, 8.0), 8.0)
    assert all(3 <= len(w) <= 5 for w in windows)
    union = np.unique(np.concatenate(windows))
    assert merged.runs[0].scans_loaded == len(union)  # each scan read once (cached)
    assert single.runs[0].scans_loaded == single.submaps
    a = read_mulran_npy(next((tmp_path / "b" / "g" / "Ouster").glob("*.npy")))
    assert a.shape == (4096, 4) and np.isfinite(a).all()


# --------------------------------------------------------------------------- bad input
@pytest.fixture()
def small_generic(tmp_path):
    cfg = DriveConfig(radius_m=25.0, laps=0.5, step_m=5.0)
    return write_generic(tmp_path, "rec", simulate_drive(cfg, LIDAR)), cfg


def test_truncated_scan_errors_then_skips(small_generic, tmp_path):
    folder, _ = small_generic
    bad = folder / "scans" / "000003.bin"
    bad.write_bytes(bad.read_bytes()[:-5])
    opts = PrepareOptions(name="rec", exclude_s=5, min_points=200)
    with pytest.raises(DataFormatError, match=r"000003\.bin.*not a multiple of 16"):
        prepare("generic", [folder], tmp_path / "o1", opts, workers=1, progress=False)
    assert not list((tmp_path / "o1").glob("*.pickle"))  # nothing half-written
    skip = PrepareOptions(name="rec", exclude_s=5, min_points=200, on_bad_scan="skip")
    s = prepare("generic", [folder], tmp_path / "o2", skip, workers=2, progress=False)
    assert s.skipped == {"unreadable_scan": 1, "unreadable_scan_files": 1}
    assert "000003.bin" in s.bad_scans[0]
    paths = load_insession_set(tmp_path / "o2" / "rec_evaluation_database.pickle").paths()
    assert len(paths) == s.submaps == s.runs[0].scans_with_pose - 1


def test_nonfinite_points_dropped_and_too_few_points_skipped(small_generic, tmp_path):
    folder, _ = small_generic
    p = folder / "scans" / "000002.bin"
    pts = np.fromfile(p, "<f4").reshape(-1, 4)
    pts[::7, 0] = np.nan
    pts[1::11, 2] = np.inf
    write_bin(p, pts)
    nonfinite = int((~np.isfinite(pts[:, :3]).all(axis=1)).sum())
    # scan 4: a bare ground plane, nothing left after ground removal
    g = np.random.default_rng(0).uniform(-20, 20, (5000, 4)).astype(np.float32)
    g[:, 2] = -1.9
    write_bin(folder / "scans" / "000004.bin", g)
    write_bin(folder / "scans" / "000005.bin", np.full((100, 4), np.nan))  # all NaN
    s = prepare("generic", [folder], tmp_path / "o", PrepareOptions(
        name="rec", exclude_s=5, min_points=200), workers=1, progress=False)
    assert s.skipped == {"too_few_points": 2}
    assert s.runs[0].points_dropped_nonfinite == nonfinite + 100
    scans = load_insession_set(tmp_path / "o" / "rec_evaluation_database.pickle").scans
    stamps = {round(x.timestamp) for x in scans}
    assert 4 not in stamps and 5 not in stamps and 2 in stamps
    assert any("too_few_points 2" in line for line in s.lines())


def test_in_session_needs_one_recording_and_cross_run_two(small_generic, tmp_path):
    folder, _ = small_generic
    other = tmp_path / "copy"
    shutil.copytree(folder, other)
    with pytest.raises(UalprError, match="in-session takes one recording"):
        prepare("generic", [folder, other], tmp_path / "o", PrepareOptions(), progress=False)
    with pytest.raises(UalprError, match="cross-run needs two or more"):
        prepare("generic", [folder], tmp_path / "o",
                PrepareOptions(protocol="cross-run"), progress=False)


def test_cross_run_recordings_in_separate_frames_meet_through_a_transform(tmp_path):
    """Two drives of one loop whose poses come from separate SLAM runs (the second's world is
    the first's moved by 500 m and turned 90 degrees): with `transforms` mapping the second
    into the first's frame the set has the positives of one frame; without, none."""
    turn = np.array([[0.0, -1.0, 0.0, 500.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0],
                     [0.0, 0.0, 0.0, 1.0]])
    common = DriveConfig(radius_m=25.0, laps=1.0, step_m=4.0)
    for r, cfg in enumerate((common, DriveConfig(radius_m=25.0, laps=1.0, step_m=4.0,
                                                 start_angle=1.0, start_time_s=100.0))):
        drive = simulate_drive(cfg, LIDAR, seed=r)
        if r == 1:  # its poses in a world frame of its own: turn^-1 of the common one
            drive = ((t, np.linalg.inv(turn) @ pose, pts) for t, pose, pts in drive)
        write_generic(tmp_path / "raw", f"run{r}", drive)
    (tmp_path / "T.txt").write_text("# run1's world -> run0's\n"
                                    + "\n".join(" ".join(map(str, row)) for row in turn))
    opts = PrepareOptions(protocol="cross-run", name="area", min_points=200, positive_m=5.0)
    inputs = [tmp_path / "raw" / "run0", tmp_path / "raw" / "run1"]
    apart = prepare("generic", inputs, tmp_path / "apart", opts, workers=1, progress=False)
    assert apart.revisits == 0 and "no query has a submap" in apart.warnings[0]
    joined = prepare("generic", inputs, tmp_path / "joined", opts, workers=1, progress=False,
                     transforms=[None, tmp_path / "T.txt"])
    assert joined.revisits == joined.queries > 0
    s = load_cross_run_set(tmp_path / "joined" / "area_evaluation_database.pickle",
                           tmp_path / "joined" / "area_evaluation_query.pickle")
    a = np.array([[e.northing, e.easting] for e in s.database[0]])
    b = np.array([[e.northing, e.easting] for e in s.database[1]])
    assert cdist(b, a).min(axis=1).max() < 5.0  # the same loop, in one frame
    with pytest.raises(UalprError, match="one file \\(or '-'\\) per --input recording"):
        prepare("generic", inputs, tmp_path / "bad", opts, workers=1, progress=False,
                transforms=[None])


def test_sets_prepared_into_one_folder_each_keep_their_radius(kitti_seq, tmp_path):
    """Several sets share a folder (two recordings and their cross-run pair, say): the prepare
    summary states every set's place radius, not only the last one's."""
    from ualpr.data.sets import find_evaluation_sets

    out = tmp_path / "out"
    prepare("kitti", [kitti_seq], out, OPTS, workers=1, progress=False)
    other = PrepareOptions(name="loop_7m", exclude_s=20.0, min_points=200, revisit_m=7.0)
    prepare("kitti", [kitti_seq], out, other, workers=1, progress=False)
    sets = {s.name: s for s in find_evaluation_sets(out)}
    assert sets["loop"].place_radius_m == 10.0 and sets["loop_7m"].place_radius_m == 7.0
    summary = json.loads((out / "prepare_summary.json").read_text())
    assert summary["sets"] == {"loop": {"protocol": "in-session", "place_radius_m": 10.0},
                               "loop_7m": {"protocol": "in-session", "place_radius_m": 7.0}}

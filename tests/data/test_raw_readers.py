"""Raw recording readers: simulated KITTI / MulRan / generic recordings read back to the poses
and points they were written from, and every kind of bad input refused with the file named."""

from __future__ import annotations

import numpy as np
import pytest

from ualpr.data.raw import (
    discover_recordings,
    load_scan,
    pose_from_quaternion,
    quaternion_from_rotation,
    read_generic,
    read_kitti,
    read_mulran,
)
from ualpr.data.synthetic.lidar import LidarConfig
from ualpr.data.synthetic.recordings import (
    DriveConfig,
    drive_poses,
    simulate_drive,
    write_bin,
    write_generic,
    write_kitti,
    write_mulran,
    write_pcd,
)
from ualpr.errors import DataFormatError

LIDAR = LidarConfig(beams=8, columns=128)
DRIVE = DriveConfig(radius_m=25.0, laps=0.3, step_m=5.0, origin=(355000.0, 4026000.0),
                    start_time_s=1.6e9)


def drive(**kw):
    cfg = DriveConfig(**{**DRIVE.__dict__, **kw})
    return cfg, simulate_drive(cfg, LIDAR)


def test_kitti_round_trip_recovers_lidar_poses_relative_to_first(tmp_path):
    cfg, scans = drive()
    seq = write_kitti(tmp_path, "07", scans)
    rec = read_kitti(seq)
    times, poses = drive_poses(cfg)
    assert len(rec) == len(times) == 10
    np.testing.assert_allclose(rec.timestamps, times, rtol=1e-6)
    np.testing.assert_allclose(rec.poses, np.linalg.inv(poses[0]) @ poses, atol=1e-6)
    np.testing.assert_allclose(rec.positions()[:, 0], rec.poses[:, 1, 3])  # northing = y
    first = rec.load(rec.paths[0])
    assert first.dtype == np.float32 and first.shape[1] == 4
    assert [s.index for s in rec] == list(range(10))
    assert discover_recordings("kitti", [tmp_path]) == [seq]


def test_kitti_without_calib_uses_poses_as_is(tmp_path):
    _, scans = drive()
    seq = write_kitti(tmp_path, "00", scans, tr=np.eye(4))
    (seq / "calib.txt").unlink()
    rec = read_kitti(seq)
    np.testing.assert_allclose(rec.poses[0], np.eye(4), atol=1e-9)


def test_mulran_matches_nearest_pose_within_tolerance(tmp_path):
    cfg, scans = drive()
    run = write_mulran(tmp_path, "DCC_01", scans, pose_offset_s=0.02)
    rec = read_mulran(run, tolerance_s=0.05)
    times, poses = drive_poses(cfg)
    assert len(rec) == len(times) and not rec.skipped
    np.testing.assert_allclose(rec.poses, poses, atol=1e-6)
    assert rec.positions()[0, 1] == pytest.approx(355025.0)  # easting = x (UTM-like)
    # a tighter tolerance leaves every scan without a pose: skipped, counted, then an error
    with pytest.raises(DataFormatError, match="no scans with poses"):
        read_mulran(run, tolerance_s=0.01)
    # a pose file covering only half the run: the rest are counted skips
    csv = run / "scan_poses.csv"
    rows = csv.read_text().splitlines()
    csv.write_text("\n".join(rows[:5]) + "\n")
    rec = read_mulran(run)
    assert len(rec) == 5 and rec.skipped == {"no_pose_within_tolerance": 5}


@pytest.mark.parametrize("suffix,layout", [(".bin", "quat"), (".npy", "matrix"),
                                           (".pcd", "quat"), (".ascii.pcd", "matrix")])
def test_generic_layouts_round_trip(tmp_path, suffix, layout):
    cfg, scans = drive()
    kept = []

    def keep(it):
        for t, pose, pts in it:
            kept.append(pts)
            yield t, pose, pts

    folder = write_generic(tmp_path, "robot", keep(scans), suffix=suffix, pose_layout=layout)
    rec = read_generic(folder)
    times, poses = drive_poses(cfg)
    np.testing.assert_allclose(rec.timestamps, times)
    np.testing.assert_allclose(rec.poses, poses, atol=1e-6)
    for path, pts in zip(rec.paths, kept):
        np.testing.assert_allclose(rec.load(path), pts, rtol=1e-5, atol=1e-5)


def test_generic_file_column_and_nanoseconds(tmp_path):
    folder = tmp_path / "rec"
    for k in range(3):
        write_bin(folder / f"scan_{k}.bin", np.ones((10, 4)))
    (folder / "poses.csv").write_text(
        "file,timestamp_ns,x,y,z,qx,qy,qz,qw\n"
        "scan_2.bin,3000000000,2,0,0,0,0,0,1\nscan_0,1000000000,0,0,0,0,0,0,1\n"
    )
    with pytest.raises(DataFormatError, match="out of order"):
        read_generic(folder)
    (folder / "poses.csv").write_text(
        "file,timestamp_ns,x,y,z,qx,qy,qz,qw\n"
        "scan_0,1000000000,0,0,0,0,0,0,1\nscan_2.bin,3000000000,2,5,0,0,0,0,1\n"
    )
    rec = read_generic(folder)
    assert [p.name for p in rec.paths] == ["scan_0.bin", "scan_2.bin"]
    np.testing.assert_allclose(rec.timestamps, [1.0, 3.0])
    np.testing.assert_allclose(rec.positions()[1], [5.0, 2.0])


def test_quaternion_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        pose = pose_from_quaternion(rng.normal(size=3), q)
        q2 = quaternion_from_rotation(pose[:3, :3])
        back = pose_from_quaternion(pose[:3, 3], q2)
        np.testing.assert_allclose(back, pose, atol=1e-9)
        np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-9)


# --------------------------------------------------------------------------- bad input
def test_truncated_bin_names_the_file(tmp_path):
    path = tmp_path / "000001.bin"
    path.write_bytes(np.ones(4 * 10, "<f4").tobytes()[:-3])
    with pytest.raises(DataFormatError, match=r"000001\.bin.*not a multiple of 16"):
        load_scan(path)


def test_pcd_truncated_and_compressed(tmp_path):
    path = tmp_path / "a.pcd"
    write_pcd(path, np.ones((100, 4)), binary=True)
    path.write_bytes(path.read_bytes()[:-10])
    with pytest.raises(DataFormatError, match=r"a\.pcd.*truncated"):
        load_scan(path)
    text = path.read_bytes().replace(b"DATA binary", b"DATA binary_compressed")
    path.write_bytes(text)
    with pytest.raises(DataFormatError, match="binary_compressed"):
        load_scan(path)


def test_kitti_fewer_poses_or_times_than_scans(tmp_path):
    _, scans = drive()
    seq = write_kitti(tmp_path, "00", scans)
    poses = seq / "poses.txt"
    poses.write_text("\n".join(poses.read_text().splitlines()[:-2]) + "\n")
    with pytest.raises(DataFormatError, match=r"poses\.txt.*fewer pose rows than scans"):
        read_kitti(seq)


def test_kitti_times_out_of_order(tmp_path):
    _, scans = drive()
    seq = write_kitti(tmp_path, "00", scans)
    times = (seq / "times.txt").read_text().splitlines()
    times[3], times[4] = times[4], times[3]
    (seq / "times.txt").write_text("\n".join(times) + "\n")
    with pytest.raises(DataFormatError, match=r"times\.txt: timestamps out of order"):
        read_kitti(seq)


def test_mulran_pose_rows_out_of_order(tmp_path):
    _, scans = drive()
    run = write_mulran(tmp_path, "R", scans)
    rows = (run / "scan_poses.csv").read_text().splitlines()
    rows[2], rows[3] = rows[3], rows[2]
    (run / "scan_poses.csv").write_text("\n".join(rows) + "\n")
    with pytest.raises(DataFormatError, match=r"scan_poses\.csv: line 4: timestamps out of order"):
        read_mulran(run)


def test_generic_row_count_and_values(tmp_path):
    _, scans = drive()
    folder = write_generic(tmp_path, "g", scans)
    csv = folder / "poses.csv"
    lines = csv.read_text().splitlines()
    csv.write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(DataFormatError, match="fewer pose rows than scans"):
        read_generic(folder)
    csv.write_text("\n".join(lines + [lines[-1]]) + "\n")
    with pytest.raises(DataFormatError, match="add a `file` column"):
        read_generic(folder)
    bad = lines.copy()
    bad[2] = bad[2].replace(bad[2].split(",")[1], "nan", 1)
    csv.write_text("\n".join(bad) + "\n")
    with pytest.raises(DataFormatError, match=r"poses\.csv: line 3: NaN"):
        read_generic(folder)
    csv.write_text("timestamp,a,b\n1,2,3\n")
    with pytest.raises(DataFormatError, match="expected at least 8 values"):
        read_generic(folder)


def test_generic_mixed_formats_refused(tmp_path):
    write_bin(tmp_path / "r" / "0.bin", np.ones((3, 4)))
    np.save(tmp_path / "r" / "1.npy", np.ones((3, 4)))
    (tmp_path / "r" / "poses.csv").write_text("0,0,0,0,0,0,0,1\n1,0,0,0,0,0,0,1\n")
    with pytest.raises(DataFormatError, match="mixed scan formats"):
        read_generic(tmp_path / "r")


def test_discover_refuses_non_recordings(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataFormatError, match="neither a mulran recording"):
        discover_recordings("mulran", [tmp_path / "empty"])
    with pytest.raises(DataFormatError, match="input not found"):
        discover_recordings("kitti", [tmp_path / "missing"])


def test_read_transform_takes_4x4_or_3x4_text_and_refuses_the_rest(tmp_path) -> None:
    import numpy as np
    import pytest

    from ualpr.data.raw import read_transform
    from ualpr.errors import DataFormatError

    t = np.eye(4)
    t[:3, 3] = [1.0, -2.0, 0.5]
    path = tmp_path / "t.txt"
    path.write_text("# p_map = T p_rec\n" + "\n".join(" ".join(map(str, r)) for r in t) + "\n")
    np.testing.assert_array_equal(read_transform(path), t)
    path.write_text(" ".join(map(str, t[:3].ravel())))
    np.testing.assert_array_equal(read_transform(path), t)
    for text, why in [("1 2 3", "12 or 16 numbers"), ("1 " * 16, "last row"),
                      ("0 " * 12, "singular"), ("x " * 12, "cannot parse"),
                      ("nan " * 12, "NaN")]:
        path.write_text(text)
        with pytest.raises(DataFormatError, match=why):
            read_transform(path)
    with pytest.raises(DataFormatError, match="cannot read"):
        read_transform(tmp_path / "none.txt")

"""Fuzzing the raw recording readers: PCD headers and data, raw `.bin` scans, and the pose,
time and calibration files of KITTI, MulRan and generic recordings."""

from __future__ import annotations

import numpy as np
import pytest
from fuzzing import mutated, outcome, scratch, text_cell
from hypothesis import given
from hypothesis import strategies as st

from ualpr.data.raw import load_scan, read_generic, read_kitti, read_mulran
from ualpr.errors import UalprError

pytestmark = pytest.mark.fuzz

FIELD_LINES = st.sampled_from([
    "FIELDS x y z intensity", "FIELDS x y z", "FIELDS x y", "FIELDS x y z rgb i",
    "FIELDS", "FIELDS x x y z"])
SIZE_LINES = st.sampled_from(["SIZE 4 4 4 4", "SIZE 4 4 4", "SIZE 8 8 8 8", "SIZE 1 2 3 4",
                              "SIZE -4 4 4 4", "SIZE 99999999999999 4 4 4", ""])
TYPE_LINES = st.sampled_from(["TYPE F F F F", "TYPE F F F", "TYPE U U I F", "TYPE Z F F F", ""])
COUNT_LINES = st.sampled_from(["COUNT 1 1 1 1", "COUNT 1 1 1", "COUNT 2 1 1 1",
                               "COUNT 0 1 1 1", "COUNT 1000000000 1 1 1", ""])
NUMBER_LINES = st.sampled_from(["WIDTH 10", "HEIGHT 1", "POINTS 10", "POINTS 0", "POINTS -1",
                                "POINTS 1000000000000", "POINTS 10.5", "WIDTH x", "POINTS",
                                "POINTS 99999999999999999999"])
DATA_LINES = st.sampled_from(["DATA binary", "DATA ascii", "DATA binary_compressed", "DATA",
                              "DATA zip"])


@st.composite
def pcd_files(draw: st.DrawFn) -> bytes:
    lines = ["# .PCD v0.7", "VERSION 0.7", draw(FIELD_LINES), draw(SIZE_LINES),
             draw(TYPE_LINES), draw(COUNT_LINES)]
    lines += draw(st.lists(NUMBER_LINES, max_size=3))
    lines.append(draw(DATA_LINES))
    header = "\n".join(draw(st.permutations(lines[:-1])) + [lines[-1]]) + "\n"
    body = draw(st.one_of(
        st.binary(max_size=200),
        st.lists(st.lists(text_cell(), min_size=1, max_size=5), max_size=10).map(
            lambda rows: "\n".join(" ".join(r) for r in rows).encode("utf-8", "surrogatepass")),
        st.just(np.arange(40, dtype="<f4").tobytes()),
    ))
    return header.encode() + body


@given(st.one_of(pcd_files(), pcd_files().flatmap(mutated)))
def test_pcd_files(data):
    path = scratch("pcd") / "000001.pcd"
    path.write_bytes(data)
    result = outcome("raw.pcd", lambda: load_scan(path), path)
    if not isinstance(result, UalprError):
        assert result.dtype == np.float32 and result.ndim == 2 and result.shape[1] == 4


@given(st.integers(0, 200), st.sampled_from([".bin", ".npy", ".txt"]))
def test_raw_scan_sizes(size, suffix):
    path = scratch("rawscan") / f"1566535000000000000{suffix}"
    path.write_bytes(np.arange(size, dtype=np.uint8).tobytes())
    outcome("raw.scan", lambda: load_scan(path), path)


POSE = ["1", "0", "0", "5", "0", "1", "0", "2", "0", "0", "1", "0"]


@st.composite
def pose_rows(draw: st.DrawFn, n: int, prefix: list[str] | None = None) -> list[list[str]]:
    """n rows of a pose table: valid mostly, a few fields replaced by fuzz, rows shortened."""
    rows = []
    for k in range(n):
        row = list(prefix(k) if callable(prefix) else []) + [
            str(float(v) + (k if i in (3, 7) else 0)) for i, v in enumerate(POSE)]
        for _ in range(draw(st.integers(0, 2))):
            row[draw(st.integers(0, len(row) - 1))] = draw(text_cell())
        if draw(st.integers(0, 9)) == 0:
            row = row[: draw(st.integers(0, len(row)))]
        rows.append(row)
    return rows


@given(st.integers(1, 4).flatmap(lambda n: st.tuples(
    st.just(n), pose_rows(n),
    st.lists(text_cell(), min_size=0, max_size=n + 1),
    st.one_of(st.none(), st.lists(text_cell(), min_size=0, max_size=13)),
    st.lists(st.sampled_from(["000000", "000001", "000002", "12", "abc", "1" * 12, "٣"]),
             min_size=1, max_size=3, unique=True))))
def test_kitti_sequences(case):
    n, rows, times, tr, names = case
    seq = scratch("kitti") / "sequences" / "00"
    (seq / "velodyne").mkdir(parents=True)
    for name in names:
        (seq / "velodyne" / f"{name}.bin").write_bytes(b"\0" * 16)
    (seq / "poses.txt").write_bytes(("\n".join(" ".join(r) for r in rows) + "\n").encode(
        "utf-8", "surrogatepass"))
    (seq / "times.txt").write_bytes("\n".join(times).encode("utf-8", "surrogatepass"))
    if tr is not None:
        (seq / "calib.txt").write_bytes(("Tr: " + " ".join(tr) + "\n").encode(
            "utf-8", "surrogatepass"))
    result = outcome("raw.kitti", lambda: read_kitti(seq))
    if not isinstance(result, UalprError):
        assert np.isfinite(result.poses).all() and np.all(np.diff(result.timestamps) > 0)


@given(st.integers(1, 4).flatmap(lambda n: st.tuples(
    pose_rows(n, prefix=lambda k: [str(1566535000000000000 + k * 100_000_000)]),
    st.lists(st.sampled_from(["1566535000000000000", "1566535000100000000", "99" * 15,
                              "1566535000200000000", "x"]), min_size=1, max_size=3,
             unique=True))))
def test_mulran_runs(case):
    rows, names = case
    run = scratch("mulran") / "DCC01"
    (run / "Ouster").mkdir(parents=True)
    for name in names:
        (run / "Ouster" / f"{name}.bin").write_bytes(b"\0" * 16)
    (run / "scan_poses.csv").write_bytes("\n".join(",".join(r) for r in rows).encode(
        "utf-8", "surrogatepass"))
    result = outcome("raw.mulran", lambda: read_mulran(run))
    if not isinstance(result, UalprError):
        assert np.isfinite(result.poses).all() and np.isfinite(result.timestamps).all()


HEADERS = st.sampled_from([
    None, "timestamp,x,y,z,qx,qy,qz,qw", "timestamp_ns,x,y,z,qx,qy,qz,qw",
    "file,timestamp,x,y,z,qx,qy,qz,qw", "x,y,z,qx,qy,qz,qw", "t,a,b",
    "timestamp," + ",".join(f"m{i}" for i in range(12)), "path,time,x,y,z,qx,qy,qz,qw"])


@given(HEADERS, st.integers(1, 3).flatmap(lambda n: st.lists(
    st.lists(text_cell(), min_size=0, max_size=14), min_size=n, max_size=n)),
    st.sampled_from([".bin", ".npy", ".pcd"]), st.integers(1, 3))
def test_generic_recordings(header, rows, suffix, scans):
    folder = scratch("generic") / "rec"
    (folder / "scans").mkdir(parents=True)
    for k in range(scans):
        (folder / "scans" / f"{k}{suffix}").write_bytes(b"\0" * 16)
    lines = ([header] if header else []) + [",".join(r) for r in rows]
    (folder / "poses.csv").write_bytes("\n".join(lines).encode("utf-8", "surrogatepass"))
    result = outcome("raw.generic", lambda: read_generic(folder))
    if not isinstance(result, UalprError):
        assert np.isfinite(result.poses).all() and len(result) >= 1

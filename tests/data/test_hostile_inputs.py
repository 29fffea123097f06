"""Issue 15's broken inputs to the format, pose and config readers, one named case each: every
one is a `UalprError` naming the file, raised before the reader allocates or converts."""

from __future__ import annotations

import os

import numpy as np
import pytest

from ualpr.configfile import read_yaml
from ualpr.data.formats import (
    read_locations_csv,
    read_mulran_npy,
    read_pointnetvlad_bin,
    read_training_pickle,
)
from ualpr.data.raw import load_scan, read_generic, read_kitti, read_mulran
from ualpr.data.safe_pickle import safe_dumps
from ualpr.data.synthetic.lidar import LidarConfig
from ualpr.data.synthetic.recordings import (
    DriveConfig,
    simulate_drive,
    write_generic,
    write_kitti,
    write_mulran,
)
from ualpr.errors import ConfigError, DataFormatError
from ualpr.evaluation.table import QueryTable

LIDAR = LidarConfig(beams=8, columns=128)
DRIVE = DriveConfig(radius_m=25.0, laps=0.3, step_m=5.0, origin=(355000.0, 4026000.0),
                    start_time_s=1.6e9)
HEADER = "timestamp,northing,easting\n"


# --------------------------------------------------------------------------- text files
@pytest.mark.parametrize("content,message", [
    (HEADER.encode() + b"1,2,3\n\xff\xfe,1,2\n", "location CSV is not UTF-8 text .*line 3"),
    (HEADER.encode() + b"12345678901234567890,1.0,2.0\n", "line 2: timestamp .* not an integer"),
    (HEADER.encode() + b"1e400,1.0,2.0\n", "line 2: timestamp '1e400'"),
    (HEADER.encode() + b"1,1e400,2\n", "line 2: northing '1e400' is not a finite"),
    (HEADER.encode() + b"1,nan,2\n", "line 2: northing 'nan'"),
    (HEADER.encode() + b"1,2\n", "line 2: 2 fields"),
    (HEADER.encode() + b'1,"' + b"x" * 200_000 + b'",2\n', "line .*not a readable CSV row"),
])
def test_location_csvs(tmp_path, content, message):
    path = tmp_path / "locations.csv"
    path.write_bytes(content)
    with pytest.raises(DataFormatError, match=f"locations.csv: {message}"):
        read_locations_csv(path)


def test_a_folder_or_a_fifo_where_a_file_should_be(tmp_path):
    (tmp_path / "dir.csv").mkdir()
    with pytest.raises(DataFormatError, match="dir.csv: location CSV is a folder"):
        read_locations_csv(tmp_path / "dir.csv")
    os.mkfifo(tmp_path / "fifo.csv")
    with pytest.raises(DataFormatError, match="fifo.csv: location CSV is not a regular file"):
        read_locations_csv(tmp_path / "fifo.csv")  # reading it would block for ever


def test_a_per_query_table_with_a_huge_integer(tmp_path):
    path = tmp_path / "queries.csv"
    cols = QueryTable.columns()
    row = {c: "0" for c in cols} | {"correct": "true", "has_true_match": "true",
                                    "db_run": "9" * 25}
    path.write_text(",".join(cols) + "\n" + ",".join(row[c] for c in cols) + "\n")
    with pytest.raises(DataFormatError, match="column db_run: bad value"):
        QueryTable.from_csv(path)


@pytest.mark.parametrize("text,message", [
    ("a: " + "[" * 5000 + "]" * 5000, "not valid YAML|nested more than"),
    ("a: &a [1, 1, 1, 1, 1, 1, 1, 1, 1, 1]\n" + "".join(
        f"{c}: &{c} [*{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}]\n"
        for p, c in zip("abcdefg", "bcdefgh")), "more than 1000000 values"),
    ("date: 2020-13-45\n", "not valid YAML"),
    ("a: [1, 2\n", "not valid YAML"),
])
def test_yaml_configs(tmp_path, text, message):
    path = tmp_path / "c.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message):
        read_yaml(path)


def test_yaml_that_is_not_text(tmp_path):
    (tmp_path / "c.yaml").write_bytes(b"seed: \xff\n")
    with pytest.raises(ConfigError, match="c.yaml: config file is not UTF-8"):
        read_yaml(tmp_path / "c.yaml")
    with pytest.raises(ConfigError, match="is a folder"):
        read_yaml(tmp_path)


# --------------------------------------------------------------------------- arrays
def test_an_8_gib_bin_is_refused_from_its_size(tmp_path):
    path = tmp_path / "1400505893170765.bin"
    with open(path, "wb") as f:  # sparse: no disk used, and never read
        f.truncate(8 << 30)
    with pytest.raises(DataFormatError, match="expected 98304 bytes .* found 8589934592"):
        read_pointnetvlad_bin(path)
    with pytest.raises(DataFormatError, match="scan file of 8589934592 bytes, more than"):
        load_scan(path)


@pytest.mark.parametrize("damage", ["empty", "magic", "header", "truncated", "object", "huge"])
def test_npy_files(tmp_path, damage):
    path = tmp_path / "s.npy"
    np.save(path, np.ones((4096, 4)))
    data = path.read_bytes()
    if damage == "empty":
        data = b""
    elif damage == "magic":
        data = data[:5]
    elif damage == "header":
        data = data[:40]
    elif damage == "truncated":
        data = data[:-8]
    elif damage == "object":
        np.save(path, np.array([{"a": 1}], dtype=object), allow_pickle=True)
        data = path.read_bytes()
    else:  # a header that promises a terabyte
        data = data.replace(b"(4096, 4)", b"(10**12,)".replace(b"10**12", b"1000000000000"))
    path.write_bytes(data)
    with pytest.raises(DataFormatError, match="s.npy"):
        read_mulran_npy(path)
    with pytest.raises(DataFormatError, match="s.npy"):
        load_scan(path)


@pytest.mark.parametrize("header", [
    b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1\nPOINTS 1000000000000\n"
    b"DATA binary\n",
    b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nPOINTS 1000000000000\nDATA ascii\n",
    b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1000000000\nPOINTS 1\nDATA binary\n",
    b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nPOINTS -5\nDATA binary\n",
    b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 0\nPOINTS 2\nDATA binary\n",
    b"FIELDS x y z\nSIZE 4 4 3\nTYPE F F F\nCOUNT 1 1 1\nPOINTS 1\nDATA binary\n",
    b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 99999999999999999999\nDATA binary\n",
])
def test_pcd_headers_are_checked_against_the_file_size(tmp_path, header):
    path = tmp_path / "a.pcd"
    path.write_bytes(b"VERSION 0.7\n" + header + b"\x00" * 64)
    with pytest.raises(DataFormatError, match=r"a\.pcd"):
        load_scan(path)


# --------------------------------------------------------------------------- pose files
def test_generic_pose_rows_of_different_lengths(tmp_path):
    folder = write_generic(tmp_path, "g", simulate_drive(DRIVE, LIDAR), pose_layout="matrix")
    lines = (folder / "poses.csv").read_text().splitlines()
    lines[3] = ",".join(lines[3].split(",")[:-3])  # still more than the 8 values of a row
    (folder / "poses.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(DataFormatError, match=r"poses\.csv: line 4: \d+ values, the first row"):
        read_generic(folder)


@pytest.mark.parametrize("tr,message", [
    ("0 0 0 0 0 0 0 0 0 0 0 0", "the calibration Tr's rotation is singular"),
    ("1 0 0 0 0 1 0 0 0 0 1", "Tr has 11 values"),
    ("1 0 0 0 0 1 0 0 0 0 1 x", "cannot parse"),
])
def test_kitti_calibration(tmp_path, tr, message):
    seq = write_kitti(tmp_path, "00", simulate_drive(DRIVE, LIDAR))
    (seq / "calib.txt").write_text(f"P0: 1 0 0 0 0 1 0 0 0 0 1 0\nTr: {tr}\n")
    with pytest.raises(DataFormatError, match=rf"calib\.txt: line 2: {message}"):
        read_kitti(seq)


def test_kitti_singular_pose(tmp_path):
    seq = write_kitti(tmp_path, "00", simulate_drive(DRIVE, LIDAR))
    lines = (seq / "poses.txt").read_text().splitlines()
    lines[1] = " ".join(["0"] * 12)
    (seq / "poses.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DataFormatError, match=r"poses\.txt: line 2: the pose's rotation"):
        read_kitti(seq)


@pytest.mark.parametrize("stamp", ["123456789012345678901", "1e400", "nan"])
def test_mulran_pose_timestamps_out_of_range(tmp_path, stamp):
    run = write_mulran(tmp_path, "R1", simulate_drive(DRIVE, LIDAR))
    lines = (run / "scan_poses.csv").read_text().splitlines()
    lines[0] = stamp + lines[0][lines[0].index(","):]
    (run / "scan_poses.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(DataFormatError, match=r"scan_poses\.csv: line 1: bad timestamp"):
        read_mulran(run)


# --------------------------------------------------------------------------- pickles
@pytest.mark.parametrize("obj,message", [
    ({0: {"query": "a.bin", "positives": [1], "negatives": []}, "1": {}},
     "keys must be integers"),
    ({0: {"query": "a.bin", "positives": [10 ** 30], "negatives": []},
      1: {"query": "b.bin", "positives": [0], "negatives": []}}, "index 1(0){30} out of range"),
    ({0: {"query": "a.bin", "positives": [True], "negatives": []},
      1: {"query": "b.bin", "positives": [0], "negatives": []}}, "integer indices"),
    ({0: {"query": "a\0.bin", "positives": [], "negatives": []}}, "not a usable file name"),
    ({0: {"query": "\ud800.bin", "positives": [], "negatives": []}}, "not a usable file name"),
    ({0: {"query": 5, "positives": [], "negatives": []}}, "non-empty string"),
])
def test_training_pickles(tmp_path, obj, message):
    path = tmp_path / "t.pickle"
    path.write_bytes(safe_dumps(obj))
    with pytest.raises(DataFormatError, match=f"t.pickle: .*{message}"):
        read_training_pickle(path)

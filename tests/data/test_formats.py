"""The real on-disk formats: read every fixture layout, write it back, compare bytes or objects;
in-code equivalents of each so a plain clone (without ../shared) tests the same properties."""

from __future__ import annotations

import os
import pickle
import sys
import types
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from ualpr.data.formats import (
    Locations,
    load_submap_xyz,
    read_cross_run_pickles,
    read_insession_pickle,
    read_locations_csv,
    read_mulran_npy,
    read_pointnetvlad_bin,
    read_training_pickle,
    write_cross_run_pickles,
    write_insession_pickle,
    write_locations_csv,
    write_mulran_npy,
    write_pointnetvlad_bin,
    write_training_pickle,
)
from ualpr.data.safe_pickle import TrainingTuple, safe_dumps, safe_load, safe_loads
from ualpr.errors import DataFormatError


# --------------------------------------------------------------------------- submaps
def test_bin_round_trip_and_errors(tmp_path):
    points = np.random.default_rng(0).uniform(-1, 1, (4096, 3))
    write_pointnetvlad_bin(tmp_path / "a.bin", points)
    assert (tmp_path / "a.bin").stat().st_size == 4096 * 3 * 8
    np.testing.assert_array_equal(read_pointnetvlad_bin(tmp_path / "a.bin"), points)
    (tmp_path / "short.bin").write_bytes((tmp_path / "a.bin").read_bytes()[:-24])
    with pytest.raises(DataFormatError, match="short.bin: expected 98304 bytes .* found 98280"):
        read_pointnetvlad_bin(tmp_path / "short.bin")
    bad = points.copy()
    bad[7, 1] = np.nan
    (tmp_path / "nan.bin").write_bytes(bad.astype("<f8").tobytes())
    with pytest.raises(DataFormatError, match="nan.bin: .*NaN"):
        read_pointnetvlad_bin(tmp_path / "nan.bin")
    with pytest.raises(DataFormatError, match="missing.bin: submap file not found"):
        read_pointnetvlad_bin(tmp_path / "missing.bin")


def test_npy_round_trip_and_errors(tmp_path):
    points = np.random.default_rng(1).normal(size=(4096, 4))
    write_mulran_npy(tmp_path / "s.npy", points)
    np.testing.assert_array_equal(read_mulran_npy(tmp_path / "s.npy"), points)
    xyz = load_submap_xyz(tmp_path / "s.npy")
    assert xyz.shape == (4096, 3) and xyz.dtype == np.float32
    np.save(tmp_path / "obj.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(DataFormatError, match="obj.npy"):
        read_mulran_npy(tmp_path / "obj.npy")
    np.save(tmp_path / "flat.npy", np.zeros(12))
    with pytest.raises(DataFormatError, match=r"flat.npy: expected an N x 3 or N x 4"):
        read_mulran_npy(tmp_path / "flat.npy")


def test_locations_csv_round_trip_and_errors(tmp_path):
    loc = Locations(np.array([1400505893170765, 1400505895170765]),
                    np.array([5735698.73399699, 5735716.40018042]),
                    np.array([619895.3715590173, 619899.0756855041]))
    write_locations_csv(tmp_path / "l.csv", loc)
    back = read_locations_csv(tmp_path / "l.csv")
    np.testing.assert_array_equal(back.timestamps, loc.timestamps)
    np.testing.assert_array_equal(back.northing, loc.northing)
    np.testing.assert_array_equal(back.easting, loc.easting)
    (tmp_path / "cols.csv").write_text("timestamp,north,easting\n1,2,3\n")
    with pytest.raises(DataFormatError, match="cols.csv: missing column.*northing"):
        read_locations_csv(tmp_path / "cols.csv")
    (tmp_path / "line.csv").write_text("timestamp,northing,easting\n1,2,3\n2,x,3\n")
    with pytest.raises(DataFormatError, match="line.csv: line 3"):
        read_locations_csv(tmp_path / "line.csv")


# --------------------------------------------------------------------------- pickles
def toy_cross_run() -> tuple[list[dict], list[dict]]:
    database = [{i: {"query": f"oxford/r{r}/pointcloud_20m/{i}.bin", "northing": 10.0 * i,
                     "easting": 0.5 * r} for i in range(3)} for r in range(2)]
    queries = [{i: {**database[r][i], 1 - r: [max(i - 1, 0), i]} for i in range(3)}
               for r in range(2)]
    return database, queries


def test_cross_run_pickles_round_trip(tmp_path):
    database, queries = toy_cross_run()
    write_cross_run_pickles(tmp_path / "d.pickle", tmp_path / "q.pickle", database, queries)
    db, q = read_cross_run_pickles(tmp_path / "d.pickle", tmp_path / "q.pickle")
    assert db == database and q == queries
    # exactly what the standard pickler writes: the original tools read it unchanged
    assert (tmp_path / "q.pickle").read_bytes() == pickle.dumps(queries, protocol=4)


def test_cross_run_positives_out_of_range(tmp_path):
    database, queries = toy_cross_run()
    queries[0][2][1] = [0, 3]
    write_cross_run_pickles(tmp_path / "d.pickle", tmp_path / "q.pickle", database, queries)
    with pytest.raises(DataFormatError, match="q.pickle: run 0 query 2: positives in run 1"):
        read_cross_run_pickles(tmp_path / "d.pickle", tmp_path / "q.pickle")


def toy_tuples() -> dict[int, TrainingTuple]:
    return {
        i: TrainingTuple(id=i, timestamp=1400505893170765 + i, rel_scan_filepath=f"r/{i}.bin",
                         positives=np.array([j for j in (i - 1, i + 1) if 0 <= j < 3], np.int64),
                         non_negatives=np.arange(3, dtype=np.int64),
                         position=np.array([5735698.0 + i, 619895.0]))
        for i in range(3)
    }


@pytest.fixture
def fake_minkloc(monkeypatch):
    """A stand-in for MinkLoc3D's `datasets.oxford` module, as the original tools import it."""

    @dataclass
    class TrainingTuple:  # noqa: F811 - deliberately the same name as MinkLoc3D's class
        id: int
        timestamp: int
        rel_scan_filepath: str
        positives: np.ndarray
        non_negatives: np.ndarray
        position: np.ndarray

    datasets = types.ModuleType("datasets")
    oxford = types.ModuleType("datasets.oxford")
    TrainingTuple.__module__ = "datasets.oxford"
    TrainingTuple.__qualname__ = "TrainingTuple"
    oxford.TrainingTuple = TrainingTuple
    datasets.oxford = oxford
    monkeypatch.setitem(sys.modules, "datasets", datasets)
    monkeypatch.setitem(sys.modules, "datasets.oxford", oxford)
    return TrainingTuple


def test_minkloc_training_pickle_is_readable_by_the_original_tools(tmp_path, fake_minkloc):
    tuples = toy_tuples()
    write_training_pickle(tmp_path / "t.pickle", tuples)
    data = (tmp_path / "t.pickle").read_bytes()
    assert b"datasets.oxford" in data and b"TrainingTuple" in data
    assert b"numpy.core.multiarray" in data and b"ualpr" not in data
    theirs = pickle.loads(data)  # what MinkLoc3D's loader does
    assert type(theirs[0]) is fake_minkloc
    assert theirs[1].positives.tolist() == [0, 2] and theirs[2].timestamp == 1400505893170767
    # and their pickles read back into ours, equal
    assert read_training_pickle(tmp_path / "t.pickle") == tuples
    (tmp_path / "theirs.pickle").write_bytes(pickle.dumps(theirs, protocol=4))
    assert read_training_pickle(tmp_path / "theirs.pickle") == tuples


def test_pointnetvlad_training_layout(tmp_path):
    tuples = toy_tuples()
    write_training_pickle(tmp_path / "p.pickle", tuples, layout="pointnetvlad")
    raw = safe_load(tmp_path / "p.pickle")
    assert raw[0] == {"query": "r/0.bin", "positives": [1], "negatives": []}
    back = read_training_pickle(tmp_path / "p.pickle")
    assert back[1].positives.tolist() == [0, 2] and back[1].non_negatives.tolist() == [0, 1, 2]


def test_both_numpy_module_names_are_read():
    arr = np.arange(4)
    ours = safe_dumps(arr)  # numpy 1.x's name, which numpy 2 also resolves
    assert b"numpy.core.multiarray" in ours and b"numpy._core" not in ours
    numpy2 = pickle.dumps(arr, protocol=4)  # numpy 2 writes numpy._core
    if int(np.__version__.split(".")[0]) >= 2:
        assert b"numpy._core.multiarray" in numpy2
    for data in (ours, numpy2):
        np.testing.assert_array_equal(safe_loads(data), arr)


@pytest.mark.parametrize("payload,asked", [
    ((os.system, ("true",)), "posix.system"),
    ((eval, ("1",)), "builtins.eval"),
])
def test_pickles_that_run_code_are_refused(tmp_path, payload, asked):
    class Exploit:
        def __reduce__(self):
            return payload

    (tmp_path / "evil.pickle").write_bytes(pickle.dumps({0: Exploit()}))
    with pytest.raises(DataFormatError, match=f"evil.pickle: refused to unpickle: .*{asked}"):
        read_insession_pickle(tmp_path / "evil.pickle")


def test_object_arrays_are_refused():
    data = pickle.dumps(np.array([{"a": 1}], dtype=object))
    with pytest.raises(DataFormatError, match="refused"):
        safe_loads(data, "obj.pickle")


def test_insession_pickle_round_trip_and_errors(tmp_path):
    scans = {i: {"query": f"D/{i}.npy", "northing": 1.0 * i, "easting": 0.0,
                 "timestamp": 100.0 + 20 * i, "tt": -1, "revisit": False} for i in range(3)}
    write_insession_pickle(tmp_path / "s.pickle", scans)
    assert read_insession_pickle(tmp_path / "s.pickle") == scans
    del scans[1]["timestamp"]
    write_insession_pickle(tmp_path / "bad.pickle", scans)
    with pytest.raises(DataFormatError, match="bad.pickle: scan 1 lacks"):
        read_insession_pickle(tmp_path / "bad.pickle")


# --------------------------------------------------------------------------- shared fixtures
def test_fixture_submaps_and_csvs_round_trip(fixtures_dir, tmp_path):
    tiny = fixtures_dir / "pointnetvlad_tiny"
    bins = sorted(tiny.glob("oxford/*/pointcloud_20m/*.bin"))
    csvs = sorted(tiny.glob("oxford/*/pointcloud_locations_20m.csv"))
    npys = sorted(tiny.glob("mulran/DCC_03/Ouster/*.npy"))
    assert (len(bins), len(csvs), len(npys)) == (12, 3, 12)
    for path in bins:
        points = read_pointnetvlad_bin(path)
        assert points.shape == (4096, 3) and np.abs(points).max() <= 1
        write_pointnetvlad_bin(tmp_path / "x.bin", points)
        assert (tmp_path / "x.bin").read_bytes() == path.read_bytes()
    for path in csvs:
        loc = read_locations_csv(path)
        assert len(loc) == 4
        assert {f"{t}.bin" for t in loc.timestamps} == {
            p.name for p in (path.parent / "pointcloud_20m").iterdir()}
        write_locations_csv(tmp_path / "x.csv", loc)
        assert (tmp_path / "x.csv").read_text().split() == path.read_text().split()
    for path in npys:
        points = read_mulran_npy(path)
        assert points.shape == (4096, 4)
        write_mulran_npy(tmp_path / "x.npy", points)
        assert (tmp_path / "x.npy").read_bytes() == path.read_bytes()


def test_fixture_pickles_round_trip(fixtures_dir, tmp_path):
    tiny = fixtures_dir / "pointnetvlad_tiny"
    db_path = tiny / "tiny_evaluation_database.pickle"
    q_path = tiny / "tiny_evaluation_query.pickle"
    database, queries = read_cross_run_pickles(db_path, q_path)
    assert len(database) == 3 and all(len(run) == 4 for run in database)
    assert sorted(k for k in queries[1][0] if isinstance(k, int)) == [0, 2]
    write_cross_run_pickles(tmp_path / "d.pickle", tmp_path / "q.pickle", database, queries)
    assert (tmp_path / "d.pickle").read_bytes() == db_path.read_bytes()
    assert (tmp_path / "q.pickle").read_bytes() == q_path.read_bytes()

    ins_path = tiny / "DCC_03_evaluation_database.pickle"
    scans = read_insession_pickle(ins_path)
    assert len(scans) == 12 and scans[5]["tt"] == 2
    write_insession_pickle(tmp_path / "s.pickle", scans)
    assert (tmp_path / "s.pickle").read_bytes() == ins_path.read_bytes()

    pnv = tiny / "training_queries_pointnetvlad.pickle"
    tuples = read_training_pickle(pnv)
    write_training_pickle(tmp_path / "p.pickle", tuples, layout="pointnetvlad")
    assert (tmp_path / "p.pickle").read_bytes() == pnv.read_bytes()

    mink = tiny / "training_queries_minkloc.pickle"
    assert b"numpy._core.multiarray" in mink.read_bytes()  # written by numpy 2
    tuples = read_training_pickle(mink)
    assert tuples[0].non_negatives.tolist() == [0, 1, 2, 4, 5, 6, 8, 9, 10]  # anchor included
    assert 0 not in tuples[0].positives
    write_training_pickle(tmp_path / "m.pickle", tuples)
    data = (tmp_path / "m.pickle").read_bytes()
    assert b"datasets.oxford" in data and b"numpy.core.multiarray" in data
    assert read_training_pickle(tmp_path / "m.pickle") == tuples
    # the PointNetVLAD layout of the same tuples is the fixture's other file
    write_training_pickle(tmp_path / "p2.pickle", tuples, layout="pointnetvlad")
    assert (tmp_path / "p2.pickle").read_bytes() == pnv.read_bytes()


def test_fixture_paths_resolve(fixtures_dir):
    tiny = fixtures_dir / "pointnetvlad_tiny"
    database, _ = read_cross_run_pickles(tiny / "tiny_evaluation_database.pickle",
                                         tiny / "tiny_evaluation_query.pickle")
    for run in database:
        for entry in run.values():
            assert (tiny / entry["query"]).is_file()
    scans = read_insession_pickle(tiny / "DCC_03_evaluation_database.pickle")
    for entry in scans.values():
        assert (tiny / "mulran" / entry["query"]).is_file()
        assert Path(entry["query"]).stem == f"{int(entry['timestamp'])}000000000"

"""Building sets from run folders: against brute-force distances, and byte for byte against the
real layouts (the shared fixtures when present, in-code equivalents always)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from conftest import make_pointnetvlad_dataset

from ualpr.data.build import (
    build_cross_run_set,
    build_insession_set,
    build_training_tuples,
    insession_cutoffs,
    read_run_folder,
    write_cross_run_set,
    write_insession_set,
)
from ualpr.data.formats import (
    Locations,
    read_training_pickle,
    write_locations_csv,
    write_training_pickle,
)
from ualpr.data.safe_pickle import safe_dump, safe_load
from ualpr.data.sets import Submap, load_cross_run_set, load_insession_set
from ualpr.errors import DataFormatError


def test_read_run_folder_paths_and_times(tmp_path):
    runs = make_pointnetvlad_dataset(tmp_path, num_runs=1, per_run=3)
    submaps = read_run_folder(tmp_path, runs[0])
    assert [s.path for s in submaps] == [
        f"{runs[0]}/pointcloud_20m/{1400000000000000 + k * 2_000_000}.bin" for k in range(3)
    ]
    assert submaps[1].timestamp == pytest.approx(1400000002.0)
    assert all((tmp_path / s.path).is_file() for s in submaps)


def test_read_run_folder_missing_submap_names_it(tmp_path):
    runs = make_pointnetvlad_dataset(tmp_path, num_runs=1, per_run=3)
    victim = read_run_folder(tmp_path, runs[0])[1].path
    (tmp_path / victim).unlink()
    with pytest.raises(DataFormatError, match=Path(victim).name):
        read_run_folder(tmp_path, runs[0])


def test_read_run_folder_empty_run(tmp_path):
    write_locations_csv(tmp_path / "r" / "pointcloud_locations_20m.csv",
                        Locations(np.zeros(0, np.int64), np.zeros(0), np.zeros(0)))
    with pytest.raises(DataFormatError, match="empty run"):
        read_run_folder(tmp_path, "r")


def brute_positives(a: list[Submap], b: list[Submap], radius: float) -> list[list[int]]:
    return [
        [j for j, y in enumerate(b)
         if np.hypot(x.northing - y.northing, x.easting - y.easting) <= radius]
        for x in a
    ]


def test_cross_run_positives_match_brute_force(tmp_path):
    names = make_pointnetvlad_dataset(tmp_path, num_runs=4, per_run=10, seed=3)
    runs = [read_run_folder(tmp_path, r) for r in names]
    s = build_cross_run_set("t", tmp_path, runs, positive_m=15.0)
    assert s.num_runs == 4
    for n in range(4):
        for m in range(4):
            if m == n:
                assert all(m not in p for p in s.positives[n])
                continue
            expected = brute_positives(s.queries[n], s.database[m], 15.0)
            assert [p[m].tolist() for p in s.positives[n]] == expected


def test_cross_run_filters_and_empty_positives(tmp_path):
    names = make_pointnetvlad_dataset(tmp_path, num_runs=2, per_run=8, seed=1)
    runs = [read_run_folder(tmp_path, r) for r in names]
    north0 = runs[0][0].northing
    # queries only at the far end; database only at the near end: no positives anywhere
    s = build_cross_run_set("f", tmp_path, runs, positive_m=5.0,
                            query_filter=lambda e: e.northing > north0 + 70,
                            database_filter=lambda e: e.northing < north0 + 20)
    assert all(e.northing > north0 + 70 for run in s.queries for e in run)
    assert all(e.northing < north0 + 20 for run in s.database for e in run)
    db_path, q_path = write_cross_run_set(s, tmp_path)
    raw_q = safe_load(q_path)
    # the key of every other run is present, even with an empty list (generate_test_sets.py)
    assert raw_q[0] and all(entry[1] == [] for entry in raw_q[0].values())
    with pytest.raises(DataFormatError, match="run 1 has no database entries"):
        build_cross_run_set("g", tmp_path, runs, database_filter=lambda e: e in runs[0])


def test_cross_run_round_trip(tmp_path):
    names = make_pointnetvlad_dataset(tmp_path, num_runs=3, per_run=5)
    runs = [read_run_folder(tmp_path, r) for r in names]
    s = build_cross_run_set("rt", tmp_path, runs)
    db_path, q_path = write_cross_run_set(s, tmp_path / "out")
    assert db_path.name == "rt_evaluation_database.pickle"
    assert q_path.name == "rt_evaluation_query.pickle"
    back = load_cross_run_set(db_path, q_path, root=tmp_path)
    assert back.name == "rt"
    assert [[e.path for e in r] for r in back.database] == [[e.path for e in r] for r in s.database]
    for n in range(3):
        for got, want in zip(back.positives[n], s.positives[n], strict=True):
            assert got.keys() == want.keys()
            assert all(np.array_equal(got[m], want[m]) for m in got)
    # writing again gives the same bytes
    db2, q2 = write_cross_run_set(back, tmp_path / "again")
    assert db2.read_bytes() == db_path.read_bytes() and q2.read_bytes() == q_path.read_bytes()


def test_training_tuples_match_brute_force(tmp_path):
    names = make_pointnetvlad_dataset(tmp_path, num_runs=3, per_run=8, seed=5)
    submaps = [s for r in names for s in read_run_folder(tmp_path, r)]
    tuples = build_training_tuples(submaps, positive_m=10.0, non_negative_m=30.0)
    near = brute_positives(submaps, submaps, 10.0)
    far = brute_positives(submaps, submaps, 30.0)
    for i, t in tuples.items():
        assert t.id == i and t.rel_scan_filepath == submaps[i].path
        assert t.timestamp == int(Path(submaps[i].path).stem)
        assert t.positives.tolist() == [j for j in near[i] if j != i]
        assert t.non_negatives.tolist() == far[i] and i in t.non_negatives
        assert t.positives.dtype == np.int64
        assert np.array_equal(t.position, [submaps[i].northing, submaps[i].easting])
    path = tmp_path / "training_queries_t.pickle"
    write_training_pickle(path, tuples)
    data = path.read_bytes()
    assert b"datasets.oxford" in data and b"numpy.core.multiarray" in data
    assert b"numpy._core" not in data
    assert read_training_pickle(path) == tuples


def dcc_like_scans() -> list[Submap]:
    """The in-session fixture's layout: 12 scans every 20 s, going out, back past three early
    places (one of them only within the released code's boundary scan), then elsewhere."""
    xy = [(0, 0), (100, 0), (200, 0), (300, 0), (400, 0), (500, 0), (400, 3), (300, 3),
          (200, 3), (0, 400), (0, 500), (0, 600)]
    return [
        Submap(f"DCC_03/Ouster/{1566535000 + 20 * k}000000000.npy", float(n), float(e),
               1566535000.0 + 20 * k)
        for k, (n, e) in enumerate(xy)
    ]


EXPECTED_TT = [-1, -1, -1, -1, -1, 2, 3, 4, 5, 6, 7, 8]
EXPECTED_REVISIT = [False] * 7 + [True, True] + [False] * 3


def test_insession_cutoffs_in_code():
    s = build_insession_set("DCC_03", Path("."), dcc_like_scans()[::-1])
    assert [e.timestamp for e in s.scans] == sorted(e.timestamp for e in s.scans)
    tt, revisit = insession_cutoffs(s.timestamps, s.positions)
    assert tt.tolist() == EXPECTED_TT
    assert revisit.tolist() == EXPECTED_REVISIT


def test_insession_cutoffs_boundary_is_strict():
    # a scan exactly 90 s older is not "more than 90 s older"
    t = np.array([0.0, 90.0, 91.0])
    tt, _ = insession_cutoffs(t, np.zeros((3, 2)))
    assert tt.tolist() == [-1, -1, 2]


def test_insession_requires_timestamps():
    with pytest.raises(DataFormatError, match="no timestamp"):
        build_insession_set("x", Path("."), [Submap("a.npy", 0.0, 0.0)])


# --------------------------------------------------------------------------- shared fixtures
def fixture_runs(tiny: Path) -> list[list[Submap]]:
    return [read_run_folder(tiny, f"oxford/{r}") for r in sorted(os.listdir(tiny / "oxford"))]


def test_fixture_cross_run_pickles_rebuilt_byte_for_byte(fixtures_dir, tmp_path):
    tiny = fixtures_dir / "pointnetvlad_tiny"
    s = build_cross_run_set("tiny", tiny, fixture_runs(tiny))
    db_path, q_path = write_cross_run_set(s, tmp_path)
    assert db_path.read_bytes() == (tiny / db_path.name).read_bytes()
    assert q_path.read_bytes() == (tiny / q_path.name).read_bytes()


def test_fixture_training_pickles_rebuilt(fixtures_dir, tmp_path):
    tiny = fixtures_dir / "pointnetvlad_tiny"
    tuples = build_training_tuples([s for run in fixture_runs(tiny) for s in run])
    write_training_pickle(tmp_path / "pnv.pickle", tuples, layout="pointnetvlad")
    assert (tmp_path / "pnv.pickle").read_bytes() == (
        tiny / "training_queries_pointnetvlad.pickle").read_bytes()
    write_training_pickle(tmp_path / "mink.pickle", tuples)
    original = read_training_pickle(tiny / "training_queries_minkloc.pickle")
    assert read_training_pickle(tmp_path / "mink.pickle") == original == tuples
    # same bytes except the numpy module name (the fixture was written by numpy 2)
    ours = (tmp_path / "mink.pickle").read_bytes()
    theirs = (tiny / "training_queries_minkloc.pickle").read_bytes()
    assert ours[11:] == theirs[11:].replace(b"\x16numpy._core.multiarray",
                                            b"\x15numpy.core.multiarray")


def test_fixture_insession_tt_and_revisit_reproduced(fixtures_dir, tmp_path):
    tiny = fixtures_dir / "pointnetvlad_tiny"
    fixture = tiny / "DCC_03_evaluation_database.pickle"
    raw = safe_load(fixture)
    assert [raw[i]["tt"] for i in sorted(raw)] == EXPECTED_TT
    assert [raw[i]["revisit"] for i in sorted(raw)] == EXPECTED_REVISIT
    s = load_insession_set(fixture)
    assert s.paths() == [e.path for e in dcc_like_scans()]
    out = write_insession_set(s, tmp_path)
    assert out.name == fixture.name
    assert out.read_bytes() == fixture.read_bytes()
    # and the in-code equivalent writes the same file
    twin = write_insession_set(build_insession_set("DCC_03", tiny, dcc_like_scans()),
                               tmp_path / "twin")
    assert twin.read_bytes() == fixture.read_bytes()


def test_insession_pickle_carries_headings_as_an_extra_key(tmp_path):
    """Headings travel as `yaw`, a key the released code never reads; scans without one are
    written exactly as before (the fixture test above), and a bad one is refused by name."""
    scans = [Submap(f"S/{i}.npy", float(i), 0.0, float(10 * i), 0.1 * i - 1) for i in range(12)]
    path = write_insession_set(build_insession_set("S", tmp_path, scans), tmp_path)
    raw = safe_load(path)
    assert set(raw[3]) == {"query", "northing", "easting", "timestamp", "tt", "revisit", "yaw"}
    back = load_insession_set(path, require_files=False)
    assert [e.yaw for e in back.scans] == pytest.approx([e.yaw for e in scans])
    raw[3]["yaw"] = float("nan")
    safe_dump(raw, path)
    with pytest.raises(DataFormatError, match=r"scan 3: 'yaw' must be a finite heading"):
        load_insession_set(path, require_files=False)

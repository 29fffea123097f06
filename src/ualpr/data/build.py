"""Building benchmark sets from run folders, as the PointNetVLAD / MinkLoc3D scripts do.

A run folder holds one submap file per timestamp and a `timestamp,northing,easting` CSV. From a
list of runs this module builds the cross-run evaluation set (positives within 25 m by KD-tree),
the training tuples (MinkLoc3D layout, 10 m / 50 m), and the in-session set of the released code
(MulRan layout, with its `tt` cut-off and `revisit` flag), and writes them byte for byte in the
layouts the original tools read. Real datasets and generated worlds go through the same code.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ualpr.data.formats import read_locations_csv, write_cross_run_pickles, write_insession_pickle
from ualpr.data.safe_pickle import TrainingTuple
from ualpr.data.sets import (
    PAPER_POSITIVE_M,
    CrossRunSet,
    InSessionSet,
    Submap,
    insession_database_sizes,
    revisits,
)
from ualpr.errors import DataFormatError


# --------------------------------------------------------------------------- run folders
def read_run_folder(
    root: str | Path,
    run: str,
    submap_dir: str = "pointcloud_20m",
    csv_name: str = "pointcloud_locations_20m.csv",
    suffix: str = ".bin",
    clock_hz: float = 1e6,
) -> list[Submap]:
    """The submaps of one run, in CSV order, with paths relative to `root`.

    `root / run / csv_name` lists `timestamp,northing,easting`; each row's submap is
    `root / run / submap_dir / <timestamp><suffix>` and must exist. `clock_hz` converts the
    integer timestamps to seconds (Oxford: microseconds; MulRan: nanoseconds, 1e9).
    """
    root = Path(root)
    csv_path = root / run / csv_name
    locations = read_locations_csv(csv_path)
    if len(locations) == 0:
        raise DataFormatError(f"{csv_path}: empty run (no submaps listed)")
    rel_dir = Path(run) / submap_dir
    submaps = []
    for t, n, e in zip(locations.timestamps, locations.northing, locations.easting, strict=True):
        rel = (rel_dir / f"{int(t)}{suffix}").as_posix()
        if not (root / rel).is_file():
            raise DataFormatError(f"{root / rel}: submap file not found (listed in {csv_path})")
        submaps.append(Submap(rel, float(n), float(e), float(t) / clock_hz))
    return submaps


def _positions(submaps: list[Submap]) -> np.ndarray:
    return np.array([[s.northing, s.easting] for s in submaps], np.float64).reshape(-1, 2)


def _within(tree_points: np.ndarray, query_points: np.ndarray, radius: float) -> list[np.ndarray]:
    """For each query point, the sorted indices of tree points within `radius` (inclusive)."""
    if len(tree_points) == 0 or len(query_points) == 0:
        return [np.zeros(0, np.int64) for _ in range(len(query_points))]
    hits = cKDTree(tree_points).query_ball_point(query_points, r=radius)
    return [np.sort(np.asarray(h, np.int64)) for h in hits]


def _stem_timestamp(rel_path: str) -> int:
    stem = Path(rel_path).stem
    if not stem.isdigit():
        raise DataFormatError(f"{rel_path}: submap name is not an integer timestamp")
    return int(stem)


# --------------------------------------------------------------------------- cross-run sets
def build_cross_run_set(
    name: str,
    root: str | Path,
    runs: list[list[Submap]],
    positive_m: float = PAPER_POSITIVE_M,
    query_filter: Callable[[Submap], bool] | None = None,
    database_filter: Callable[[Submap], bool] | None = None,
) -> CrossRunSet:
    """A cross-run set: per run, the database (entries passing `database_filter`) and the queries
    (entries passing `query_filter`, e.g. Oxford's test regions), with each query's positives in
    every other run within `positive_m` metres. A query without positives in a run gets an empty
    list there (it is then not evaluated against that run)."""
    if not runs:
        raise DataFormatError(f"set {name!r}: no runs given")
    database = [[s for s in run if database_filter is None or database_filter(s)] for run in runs]
    queries = [[s for s in run if query_filter is None or query_filter(s)] for run in runs]
    for r, run in enumerate(database):
        if not run:
            raise DataFormatError(f"set {name!r}: run {r} has no database entries")
    db_xy = [_positions(run) for run in database]
    trees = [cKDTree(xy) for xy in db_xy]
    positives: list[list[dict[int, np.ndarray]]] = []
    for n, run in enumerate(queries):
        q_xy = _positions(run)
        per_run: dict[int, list[np.ndarray]] = {}
        for m, tree in enumerate(trees):
            if m == n:
                continue
            hits = tree.query_ball_point(q_xy, r=positive_m) if len(q_xy) else []
            per_run[m] = [np.sort(np.asarray(h, np.int64)) for h in hits]
        positives.append([{m: per_run[m][i] for m in per_run} for i in range(len(run))])
    return CrossRunSet(name, Path(root), database, queries, positives, positive_m)


def cross_run_pickle_objects(s: CrossRunSet) -> tuple[list[dict[int, dict]], list[dict[int, dict]]]:
    """The set as the plain objects of PointNetVLAD's evaluation pickles.

    Every query entry carries an int key for every OTHER run, holding a (possibly empty) sorted list
    of Python ints, as `generate_test_sets.py` writes them.
    """
    database = [
        {i: {"query": e.path, "northing": float(e.northing), "easting": float(e.easting)}
         for i, e in enumerate(run)}
        for run in s.database
    ]
    queries = []
    for n, run in enumerate(s.queries):
        out: dict[int, dict] = {}
        for i, e in enumerate(run):
            entry: dict = {"query": e.path, "northing": float(e.northing),
                           "easting": float(e.easting)}
            for m in range(s.num_runs):
                if m != n:
                    entry[m] = [int(j) for j in s.positives[n][i].get(m, ())]
            out[i] = entry
        queries.append(out)
    return database, queries


def write_cross_run_set(s: CrossRunSet, out_dir: str | Path) -> tuple[Path, Path]:
    """Write `<name>_evaluation_database.pickle` and `<name>_evaluation_query.pickle`."""
    out_dir = Path(out_dir)
    db_path = out_dir / f"{s.name}_evaluation_database.pickle"
    q_path = out_dir / f"{s.name}_evaluation_query.pickle"
    database, queries = cross_run_pickle_objects(s)
    write_cross_run_pickles(db_path, q_path, database, queries)
    return db_path, q_path


# --------------------------------------------------------------------------- training tuples
def build_training_tuples(
    submaps: list[Submap], positive_m: float = 10.0, non_negative_m: float = 50.0
) -> dict[int, TrainingTuple]:
    """MinkLoc3D training tuples over all `submaps` (all runs pooled, in the given order).

    positives: other submaps within `positive_m` (the anchor excluded); non_negatives: every submap
    within `non_negative_m`, the anchor included, as MinkLoc3D writes them. MulRan uses 10 / 20 m.
    Timestamps are the integer stems of the submap files.
    """
    if not submaps:
        raise DataFormatError("no submaps to build training tuples from")
    xy = _positions(submaps)
    near = _within(xy, xy, positive_m)
    non_neg = _within(xy, xy, non_negative_m)
    tuples = {}
    for i, s in enumerate(submaps):
        tuples[i] = TrainingTuple(
            id=i,
            timestamp=_stem_timestamp(s.path),
            rel_scan_filepath=s.path,
            positives=near[i][near[i] != i],
            non_negatives=non_neg[i],
            position=xy[i].copy(),
        )
    return tuples


def pool_training_tuples(parts: list[dict[int, TrainingTuple]]) -> dict[int, TrainingTuple]:
    """Several training sets as one, indices renumbered: positives and non-negatives stay
    within their own part (the parts' coordinates are not comparable), so every other part's
    submap is a negative, as a different place is."""
    pooled: dict[int, TrainingTuple] = {}
    for part in parts:
        offset = len(pooled)
        if sorted(part) != list(range(len(part))):
            raise ValueError("training tuples must be keyed 0..N-1")
        for i in sorted(part):
            t = part[i]
            pooled[offset + i] = TrainingTuple(
                id=offset + i, timestamp=t.timestamp, rel_scan_filepath=t.rel_scan_filepath,
                positives=np.asarray(t.positives, np.int64) + offset,
                non_negatives=np.asarray(t.non_negatives, np.int64) + offset,
                position=np.asarray(t.position, np.float64).copy())
    return pooled


# --------------------------------------------------------------------------- in-session sets
def build_insession_set(name: str, root: str | Path, scans: list[Submap]) -> InSessionSet:
    """A MulRan-style in-session set: one run's scans, sorted by time (seconds, required)."""
    if not scans:
        raise DataFormatError(f"set {name!r}: empty run")
    times = np.array([s.timestamp for s in scans], np.float64)
    if not np.isfinite(times).all():
        bad = scans[int(np.flatnonzero(~np.isfinite(times))[0])]
        raise DataFormatError(f"set {name!r}: scan {bad.path} has no timestamp")
    order = np.argsort(times, kind="stable")
    return InSessionSet(name, Path(root), [scans[i] for i in order])


def insession_cutoffs(
    timestamps: np.ndarray, positions: np.ndarray, exclude_s: float = 90.0, revisit_m: float = 10.0
) -> tuple[np.ndarray, np.ndarray]:
    """The released code's `tt` and `revisit` per scan (timestamps sorted ascending).

    For a query, `tt` is its database size with the released code's extra boundary scan
    (`range(tt)`); non-queries get `tt = -1`. `revisit`: some scan of `range(tt)` lies within
    `revisit_m`. Both from the one definition of the in-session database (`ualpr.data.sets`).
    """
    sizes = insession_database_sizes(timestamps, exclude_s, "released")
    return np.where(sizes > 0, sizes, -1).astype(np.int64), revisits(positions, sizes, revisit_m)


def write_insession_set(
    s: InSessionSet, out_dir: str | Path, exclude_s: float = 90.0, revisit_m: float = 10.0
) -> Path:
    """Write `<name>_evaluation_database.pickle` in the released code's MulRan layout:
    `{i: {query, northing, easting, timestamp (s), tt, revisit}}`, plus `yaw` (radians) where
    the scan's heading is known: an extra key the released code never reads."""
    path = Path(out_dir) / f"{s.name}_evaluation_database.pickle"
    times = s.timestamps
    if len(times) > 1 and not np.all(np.diff(times) >= 0):
        raise ValueError(f"set {s.name!r}: scans are not in time order")
    tt, revisit = insession_cutoffs(times, s.positions, exclude_s, revisit_m)
    scans = {
        i: {
            "query": e.path, "northing": float(e.northing), "easting": float(e.easting),
            "timestamp": float(e.timestamp), "tt": int(tt[i]), "revisit": bool(revisit[i]),
            **({"yaw": float(e.yaw)} if np.isfinite(e.yaw) else {}),
        }
        for i, e in enumerate(s.scans)
    }
    write_insession_pickle(path, scans)
    return path

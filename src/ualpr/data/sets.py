"""Benchmark sets: the objects every protocol, trainer and generator agrees on.

Real Oxford / NUS / MulRan pickles and generated worlds produce the same `CrossRunSet`,
`InSessionSet` and training dicts, so nothing downstream can tell them apart.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from scipy.spatial import cKDTree

from ualpr.data.formats import (
    BIN_BYTES,
    read_cross_run_pickles,
    read_insession_pickle,
    read_training_pickle,
)
from ualpr.data.safe_pickle import TrainingTuple
from ualpr.errors import DataFormatError, UalprError


@dataclass(frozen=True)
class Submap:
    """One submap: its path relative to the set's root, its planar position, its time in seconds
    and the sensor's heading in radians in the map frame (NaN where unknown; in-session sets
    carry it to tell revisits driven the same way from reverse ones)."""

    path: str
    northing: float
    easting: float
    timestamp: float = float("nan")
    yaw: float = float("nan")


# The paper's place radii (REFERENCE.md): cross-run positives within 25 m, in-session revisits
# within 10 m. A set made with other radii says so in its folder's metadata (`stated_radius`).
PAPER_POSITIVE_M = 25.0
PAPER_REVISIT_M = 10.0


@dataclass
class CrossRunSet:
    """Oxford / NUS style: runs of the same area; each run's queries against every other run.

    `positives[n][i][m]` lists the database indices of run m within `place_radius_m` of query i
    of run n. The radius belongs to the set: the protocol hands it to every matcher, whose
    "other place" is anything farther away (None: not stated, the paper's 25 m).
    """

    name: str
    root: Path
    database: list[list[Submap]]
    queries: list[list[Submap]]
    positives: list[list[dict[int, np.ndarray]]]
    place_radius_m: float | None = None

    @property
    def num_runs(self) -> int:
        return len(self.database)

    def paths(self) -> list[str]:
        """Every distinct submap path of the set, database entries first, in a fixed order."""
        seen: dict[str, None] = {}
        for runs in (self.database, self.queries):
            for run in runs:
                for s in run:
                    seen.setdefault(s.path, None)
        return list(seen)


@dataclass
class InSessionSet:
    """MulRan style: one sequence in time order, evaluated against its own past.

    `place_radius_m`: the revisit radius the set was made with (None: not stated, the paper's
    10 m), the protocol's default radius for it."""

    name: str
    root: Path
    scans: list[Submap]
    place_radius_m: float | None = None

    def paths(self) -> list[str]:
        return [s.path for s in self.scans]

    @property
    def timestamps(self) -> np.ndarray:
        return np.array([s.timestamp for s in self.scans], np.float64)

    @property
    def positions(self) -> np.ndarray:
        return np.array([[s.northing, s.easting] for s in self.scans], np.float64)

    @property
    def yaws(self) -> np.ndarray:
        return np.array([s.yaw for s in self.scans], np.float64)


EvaluationSet = CrossRunSet | InSessionSet
Boundary = Literal["paper", "released"]
DB_SUFFIX = "_evaluation_database.pickle"
QUERY_SUFFIX = "_evaluation_query.pickle"


def insession_database_sizes(
    timestamps: np.ndarray, exclude_s: float = 90.0, boundary: Boundary = "paper",
) -> np.ndarray:
    """Per scan (time-sorted), how many of the earliest scans form its database; 0 = not a query.

    paper: the scans more than `exclude_s` older; released: those plus one boundary scan (the
    released code's `range(tt)`). A scan is a query when some scan is more than `exclude_s`
    older. The one definition of the in-session database, for the protocol and the pickles.
    """
    if boundary not in ("paper", "released"):
        raise ValueError(f"unknown boundary {boundary!r}: use 'paper' or 'released'")
    timestamps = np.asarray(timestamps, np.float64)
    older = np.searchsorted(timestamps, timestamps - exclude_s, side="left").astype(np.int64)
    if boundary == "released":
        older = np.where(older > 0, older + 1, 0)
    return older


def revisits(positions: np.ndarray, sizes: np.ndarray, radius_m: float) -> np.ndarray:
    """Per scan (time-sorted), whether one of the first `sizes[i]` scans (its database) lies
    within `radius_m`: the query has a true match. False where `sizes[i]` is 0."""
    positions = np.asarray(positions, np.float64).reshape(-1, 2)
    sizes = np.asarray(sizes, np.int64)
    out = np.zeros(len(sizes), bool)
    queries = np.flatnonzero(sizes > 0)
    if len(queries) == 0:
        return out
    hits = cKDTree(positions).query_ball_point(positions[queries], r=radius_m)
    out[queries] = [bool(h) and min(h) < n for h, n in zip(hits, sizes[queries], strict=True)]
    return out


REVERSE_DEG = 90.0  # a revisit whose heading differs by more than this is driven in reverse


def heading_changes(positions: np.ndarray, yaws: np.ndarray, sizes: np.ndarray,
                    radius_m: float) -> np.ndarray:
    """Per scan (time-sorted), the smallest heading difference in degrees [0, 180] between the
    scan and any scan of its database (the first `sizes[i]`) within `radius_m`: about 0 when
    the place was driven the same way before, above `REVERSE_DEG` only when no earlier visit
    within the radius was driven within 90 degrees of this heading (a revisit in reverse).
    NaN for a scan that is no revisit or whose headings are unknown."""
    positions = np.asarray(positions, np.float64).reshape(-1, 2)
    yaws, sizes = np.asarray(yaws, np.float64), np.asarray(sizes, np.int64)
    out = np.full(len(sizes), np.nan)
    tree = cKDTree(positions) if len(positions) else None
    for i in np.flatnonzero(revisits(positions, sizes, radius_m)):
        hits = np.asarray(tree.query_ball_point(positions[i], r=radius_m), np.int64)
        hits = hits[hits < sizes[i]]
        out[i] = np.degrees(np.abs(np.angle(np.exp(1j * (yaws[i] - yaws[hits]))))).min()
    return out


BENCHMARK_JSON = "benchmark.json"  # `ualpr generate`'s description of the sets it wrote
PREPARE_JSON = "prepare_summary.json"  # `ualpr prepare`'s


def stated_radius(folder: Path, name: str) -> float | None:
    """The place radius that set `name` in `folder` was made with, as its folder's metadata
    states it (`benchmark.json` of `ualpr generate`, `prepare_summary.json` of `ualpr prepare`),
    else None (a dataset made elsewhere: the paper's radius applies)."""
    import json

    for file in (BENCHMARK_JSON, PREPARE_JSON):
        path = Path(folder) / file
        if not path.is_file():
            continue
        try:
            meta = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise DataFormatError(f"{path}: not readable JSON ({exc})") from None
        radius = _radius_entry(meta, name)
        if radius is not None:
            if not (isinstance(radius, (int, float)) and not isinstance(radius, bool)
                    and np.isfinite(radius) and radius > 0):
                raise DataFormatError(f"{path}: set {name!r}: place_radius_m must be a "
                                      f"positive number, got {radius!r}")
            return float(radius)
    return None


def _radius_entry(meta: object, name: str) -> object:
    """Set `name`'s radius in a metadata document: an entry of its `sets` (a list of entries
    with a name, or a mapping by name) holding `place_radius_m`, else the protocol's own key
    (`positive_m` cross-run, `revisit_m` in-session); an older prepare summary states only its
    last set's options."""
    if not isinstance(meta, dict):
        return None
    sets = meta.get("sets")
    entries = (sets.items() if isinstance(sets, dict) else
               ((e.get("name"), e) for e in sets if isinstance(e, dict))
               if isinstance(sets, list) else ())
    for key, entry in entries:
        if key == name and isinstance(entry, dict) and entry.get("protocol") != "training":
            if "place_radius_m" in entry:
                return entry["place_radius_m"]
            return entry.get("positive_m" if entry.get("protocol") == "cross-run"
                             else "revisit_m")
    options = meta.get("options")
    if meta.get("name") == name and isinstance(options, dict):
        return options.get("positive_m" if meta.get("protocol") == "cross-run"
                           else "revisit_m")
    return None


def _submap(entry: dict) -> Submap:
    return Submap(
        path=str(entry["query"]),
        northing=float(entry["northing"]),
        easting=float(entry["easting"]),
        timestamp=float(entry.get("timestamp", float("nan"))),
        yaw=float(entry.get("yaw", float("nan"))),
    )


def resolve_root(
    pickle_path: Path, first_rel_path: str, root: Path | None = None, required: bool = True
) -> Path:
    """The folder the pickle's relative paths start from.

    Tried in order: an explicit root, the pickle's folder, then each of its sub-folders (the
    in-session pickles of the released code sit beside a `mulran/` folder holding the scans).
    With `required=False` (evaluating precomputed descriptors needs no submaps) a root that holds
    no submap falls back to the explicit root or the pickle's folder instead of failing.
    """
    if root is not None:
        if required and not (root / first_rel_path).exists():
            raise DataFormatError(f"{root / first_rel_path}: submap file not found "
                                  f"(first entry of {pickle_path})")
        return root
    base = pickle_path.parent
    candidates = [base] + sorted(p for p in base.iterdir() if p.is_dir())
    for c in candidates:
        if (c / first_rel_path).exists():
            return c
    if not required:
        return base
    raise DataFormatError(
        f"{pickle_path}: cannot find its first submap {first_rel_path!r} under {base} or its "
        "sub-folders; pass the dataset root explicitly"
    )


def check_submap_files(root: Path, paths: list[str]) -> None:
    """Every submap exists under `root`, and every `.bin` has exactly the PointNetVLAD size.

    Only file sizes are read (one stat per file), so a whole benchmark is checked in moments
    before any long computation starts.
    """
    for rel in paths:
        path = root / rel
        try:
            size = path.stat().st_size
        except FileNotFoundError:
            raise DataFormatError(f"{path}: submap file not found") from None
        except OSError as exc:
            raise DataFormatError(f"{path}: cannot read submap: {exc.strerror}") from None
        if path.suffix == ".bin" and size != BIN_BYTES:
            raise DataFormatError(
                f"{path}: expected {BIN_BYTES} bytes (4096 x 3 float64), found {size}"
            )


def _submaps(path: Path, entries: dict, what: str) -> list[Submap]:
    out = []
    for i in sorted(entries):
        try:
            out.append(_submap(entries[i]))
        except (TypeError, ValueError):
            raise DataFormatError(
                f"{path}: {what} {i}: 'query' must be a path and 'northing', 'easting' "
                "(and 'timestamp') numbers"
            ) from None
    return out


def load_cross_run_set(
    database_pickle: str | Path, query_pickle: str | Path,
    name: str | None = None, root: str | Path | None = None, require_files: bool = True,
) -> CrossRunSet:
    database_pickle, query_pickle = Path(database_pickle), Path(query_pickle)
    raw_db, raw_q = read_cross_run_pickles(database_pickle, query_pickle)
    database = [_submaps(database_pickle, run, f"run {r} entry") for r, run in enumerate(raw_db)]
    for r, run in enumerate(raw_db):
        if sorted(run) != list(range(len(run))):
            raise DataFormatError(f"{database_pickle}: run {r} keys are not 0..N-1")
    for r, run in enumerate(database):
        if not run:
            raise DataFormatError(f"{database_pickle}: run {r} is empty")
    queries, positives = [], []
    for n, run in enumerate(raw_q):
        keys = sorted(run)
        queries.append(_submaps(query_pickle, run, f"run {n} query"))
        positives.append([
            {m: np.asarray(run[i][m], np.int64)
             for m in range(len(raw_db)) if m != n and m in run[i]}
            for i in keys
        ])
    if not any(len(p) for run in positives for query in run for p in query.values()):
        swapped = any(isinstance(k, int) for run in raw_db for e in run.values() for k in e)
        raise DataFormatError(
            f"{query_pickle}: no query has a true match in another run, so there is nothing to "
            "evaluate" + (f"; {database_pickle} holds the positives: are --database-pickle and "
                          "--query-pickle swapped?" if swapped else ""))
    first = database[0][0].path
    root_path = resolve_root(database_pickle, first, Path(root) if root else None, require_files)
    if name is None:
        name = database_pickle.name.removesuffix(".pickle").removesuffix("_evaluation_database")
    return CrossRunSet(name, root_path, database, queries, positives,
                       stated_radius(database_pickle.parent, name))


def load_insession_set(
    pickle_path: str | Path, name: str | None = None, root: str | Path | None = None,
    require_files: bool = True,
) -> InSessionSet:
    pickle_path = Path(pickle_path)
    raw = read_insession_pickle(pickle_path)
    scans = _submaps(pickle_path, raw, "scan")
    if not all(np.isfinite(s.timestamp) for s in scans):
        raise DataFormatError(f"{pickle_path}: every scan needs a finite 'timestamp'")
    times = np.array([s.timestamp for s in scans])
    if not np.all(np.diff(times) >= 0):
        raise DataFormatError(f"{pickle_path}: scans are not in time order")
    root_path = resolve_root(pickle_path, scans[0].path, Path(root) if root else None,
                             require_files)
    if name is None:
        name = pickle_path.name.removesuffix(".pickle").removesuffix("_evaluation_database")
    return InSessionSet(name, root_path, scans, stated_radius(pickle_path.parent, name))


@dataclass
class TrainingSet:
    """Training tuples plus the folder their paths start from."""

    name: str
    root: Path
    tuples: dict[int, TrainingTuple]

    def __len__(self) -> int:
        return len(self.tuples)


def load_training_set(
    pickle_path: str | Path, name: str | None = None, root: str | Path | None = None,
) -> TrainingSet:
    pickle_path = Path(pickle_path)
    tuples = read_training_pickle(pickle_path)
    root_path = resolve_root(pickle_path, tuples[0].rel_scan_filepath, Path(root) if root else None)
    if name is None:
        name = pickle_path.name.removesuffix(".pickle").removeprefix("training_queries_")
    return TrainingSet(name, root_path, tuples)


def load_evaluation_set(
    database_pickle: str | Path | None = None, query_pickle: str | Path | None = None,
    insession_pickle: str | Path | None = None, root: str | Path | None = None,
) -> EvaluationSet:
    """The set named by its pickles: a cross-run set's two, or an in-session set's one. With a
    `root`, every submap file is checked to exist (and `.bin` sizes) before anything else."""
    cross = database_pickle is not None or query_pickle is not None
    if cross and insession_pickle is not None:
        raise UalprError("give either --database-pickle/--query-pickle or --insession-pickle")
    require = root is not None
    if cross:
        if database_pickle is None or query_pickle is None:
            raise UalprError("a cross-run set needs both --database-pickle and --query-pickle")
        s: EvaluationSet = load_cross_run_set(database_pickle, query_pickle, root=root,
                                              require_files=require)
    elif insession_pickle is not None:
        s = load_insession_set(insession_pickle, root=root, require_files=require)
    else:
        raise UalprError("no benchmark set: give --database-pickle and --query-pickle, "
                         "or --insession-pickle")
    if require:
        check_submap_files(s.root, s.paths())
    return s


def find_evaluation_sets(
    data: str | Path, names: Sequence[str] | None = None,
) -> list[EvaluationSet]:
    """The evaluation sets of a benchmark folder: `<name>_evaluation_database.pickle` with its
    `_query` pickle (cross-run) or alone (in-session); `names` restricts and orders them."""
    data = Path(data)
    if not data.is_dir():
        raise UalprError(f"--data {data}: not a folder")
    found: dict[str, EvaluationSet] = {}
    held = sorted(data.glob(f"*{DB_SUFFIX}"))
    missing = sorted(set(names or ()) - {db.name.removesuffix(DB_SUFFIX) for db in held})
    if missing:  # before any set is read
        available = ", ".join(db.name.removesuffix(DB_SUFFIX) for db in held) or "none"
        raise UalprError(f"--data {data}: no evaluation set {missing[0]!r} (its sets: "
                         f"{available})")
    for db in held:
        name = db.name.removesuffix(DB_SUFFIX)
        if names is not None and name not in names:
            continue
        query = db.with_name(f"{name}{QUERY_SUFFIX}")
        found[name] = (load_cross_run_set(db, query, name=name) if query.is_file()
                       else load_insession_set(db, name=name))
    if names is not None:
        return [found[n] for n in names]
    if not found:
        raise UalprError(f"--data {data}: no *{DB_SUFFIX} evaluation sets found")
    return list(found.values())

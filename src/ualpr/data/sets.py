"""Benchmark sets: the objects every protocol, trainer and generator agrees on.

Real Oxford / NUS / MulRan pickles and generated worlds produce the same `CrossRunSet`,
`InSessionSet` and training dicts, so nothing downstream can tell them apart.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ualpr.data.formats import (
    BIN_BYTES,
    read_cross_run_pickles,
    read_insession_pickle,
    read_training_pickle,
)
from ualpr.data.safe_pickle import TrainingTuple
from ualpr.errors import DataFormatError


@dataclass(frozen=True)
class Submap:
    """One submap: its path relative to the set's root, its planar position, its time in seconds."""

    path: str
    northing: float
    easting: float
    timestamp: float = float("nan")


@dataclass
class CrossRunSet:
    """Oxford / NUS style: runs of the same area; each run's queries against every other run.

    `positives[n][i][m]` lists the database indices of run m within 25 m of query i of run n.
    """

    name: str
    root: Path
    database: list[list[Submap]]
    queries: list[list[Submap]]
    positives: list[list[dict[int, np.ndarray]]]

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
    """MulRan style: one sequence in time order, evaluated against its own past."""

    name: str
    root: Path
    scans: list[Submap]

    def paths(self) -> list[str]:
        return [s.path for s in self.scans]

    @property
    def timestamps(self) -> np.ndarray:
        return np.array([s.timestamp for s in self.scans], np.float64)

    @property
    def positions(self) -> np.ndarray:
        return np.array([[s.northing, s.easting] for s in self.scans], np.float64)


def _submap(entry: dict) -> Submap:
    return Submap(
        path=str(entry["query"]),
        northing=float(entry["northing"]),
        easting=float(entry["easting"]),
        timestamp=float(entry.get("timestamp", float("nan"))),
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
    first = database[0][0].path
    root_path = resolve_root(database_pickle, first, Path(root) if root else None, require_files)
    if name is None:
        name = database_pickle.name.removesuffix(".pickle").removesuffix("_evaluation_database")
    return CrossRunSet(name, root_path, database, queries, positives)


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
    return InSessionSet(name, root_path, scans)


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

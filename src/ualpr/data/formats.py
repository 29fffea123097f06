"""The real benchmarks' on-disk formats: submaps, location CSVs, evaluation and training pickles.

Every reader validates what it reads and raises `DataFormatError` naming the file and the problem;
every writer writes atomically and in the exact layout the original tools read (REFERENCE.md).
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from ualpr.data.safe_pickle import TrainingTuple, safe_dump, safe_load
from ualpr.errors import DataFormatError
from ualpr.fileio import atomic_path, write_text_atomic

POINTS_PER_SUBMAP = 4096
BIN_BYTES = POINTS_PER_SUBMAP * 3 * 8


# --------------------------------------------------------------------------- submaps
def read_pointnetvlad_bin(path: str | Path) -> np.ndarray:
    """A PointNetVLAD submap: headerless little-endian float64, exactly 4096 x 3, in [-1, 1]."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise DataFormatError(f"{path}: submap file not found") from None
    except OSError as exc:
        raise DataFormatError(f"{path}: cannot read submap: {exc.strerror}") from None
    if len(data) != BIN_BYTES:
        raise DataFormatError(
            f"{path}: expected {BIN_BYTES} bytes (4096 x 3 float64), found {len(data)}"
        )
    points = np.frombuffer(data, dtype="<f8").reshape(POINTS_PER_SUBMAP, 3)
    if not np.isfinite(points).all():
        raise DataFormatError(f"{path}: submap holds NaN or infinite coordinates")
    return points.astype(np.float64)


def write_pointnetvlad_bin(path: str | Path, points: np.ndarray) -> None:
    points = np.asarray(points)
    if points.shape != (POINTS_PER_SUBMAP, 3):
        raise ValueError(f"{path}: a PointNetVLAD submap is 4096 x 3, got {points.shape}")
    with atomic_path(path) as tmp:
        tmp.write_bytes(points.astype("<f8").tobytes())


def read_mulran_npy(path: str | Path) -> np.ndarray:
    """A MulRan-style submap: `.npy` float array of N x 3 or N x 4 (x, y, z[, reflectance])."""
    path = Path(path)
    try:
        points = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise DataFormatError(f"{path}: submap file not found") from None
    except (OSError, ValueError) as exc:
        raise DataFormatError(f"{path}: not a readable .npy array: {exc}") from None
    if points.ndim != 2 or points.shape[1] not in (3, 4) or points.shape[0] == 0:
        raise DataFormatError(f"{path}: expected an N x 3 or N x 4 array, found {points.shape}")
    if not np.issubdtype(points.dtype, np.floating):
        raise DataFormatError(f"{path}: expected a float array, found {points.dtype}")
    if not np.isfinite(points[:, :3]).all():
        raise DataFormatError(f"{path}: submap holds NaN or infinite coordinates")
    return points.astype(np.float64)


def write_mulran_npy(path: str | Path, points: np.ndarray) -> None:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] not in (3, 4):
        raise ValueError(f"{path}: a MulRan-style submap is N x 3 or N x 4, got {points.shape}")
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.save(f, points, allow_pickle=False)


def load_submap_xyz(path: str | Path) -> np.ndarray:
    """The x, y, z of a submap in either format, as float32 (N, 3), exactly as stored."""
    path = Path(path)
    if path.suffix == ".bin":
        return read_pointnetvlad_bin(path).astype(np.float32)
    if path.suffix == ".npy":
        return read_mulran_npy(path)[:, :3].astype(np.float32)
    raise DataFormatError(f"{path}: unknown submap format (expected .bin or .npy)")


# --------------------------------------------------------------------------- location CSVs
@dataclass(frozen=True)
class Locations:
    """A run's location CSV: one row per submap."""

    timestamps: np.ndarray  # int64 (microseconds for Oxford; any integer clock)
    northing: np.ndarray  # float64, metres
    easting: np.ndarray  # float64, metres

    def __len__(self) -> int:
        return len(self.timestamps)


def read_locations_csv(path: str | Path) -> Locations:
    """`timestamp,northing,easting` CSV (PointNetVLAD / NUS); extra columns are ignored."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise DataFormatError(f"{path}: location CSV not found") from None
    reader = csv.reader(io.StringIO(text))
    header = [h.strip() for h in next(reader, [])]
    needed = ("timestamp", "northing", "easting")
    missing = [c for c in needed if c not in header]
    if missing:
        raise DataFormatError(f"{path}: missing column(s) {', '.join(missing)} (header {header})")
    cols = [header.index(c) for c in needed]
    ts, no, ea = [], [], []
    for line_no, row in enumerate(reader, start=2):
        if not row or all(not c.strip() for c in row):
            continue
        try:
            ts.append(int(float(row[cols[0]])) if "." in row[cols[0]] else int(row[cols[0]]))
            no.append(float(row[cols[1]]))
            ea.append(float(row[cols[2]]))
        except (ValueError, IndexError):
            raise DataFormatError(f"{path}: line {line_no}: cannot parse {row}") from None
    locations = Locations(
        np.array(ts, np.int64), np.array(no, np.float64), np.array(ea, np.float64)
    )
    if not (np.isfinite(locations.northing).all() and np.isfinite(locations.easting).all()):
        raise DataFormatError(f"{path}: NaN or infinite positions")
    return locations


def write_locations_csv(path: str | Path, locations: Locations) -> None:
    lines = ["timestamp,northing,easting"]
    lines += [
        f"{int(t)},{float(n)!r},{float(e)!r}"
        for t, n, e in zip(locations.timestamps, locations.northing, locations.easting)
    ]
    write_text_atomic(path, "\n".join(lines) + "\n")


# --------------------------------------------------------------------------- evaluation pickles
def _expect(cond: bool, path: Path, what: str) -> None:
    if not cond:
        raise DataFormatError(f"{path}: {what}")


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)


def read_cross_run_pickles(
    database_path: str | Path, query_path: str | Path
) -> tuple[list[dict[int, dict]], list[dict[int, dict]]]:
    """The PointNetVLAD evaluation pickles: one dict per run, validated against each other."""
    database_path, query_path = Path(database_path), Path(query_path)
    database, queries = safe_load(database_path), safe_load(query_path)
    for path, obj in ((database_path, database), (query_path, queries)):
        _expect(isinstance(obj, list) and bool(obj), path,
                "expected a non-empty list with one dict per run")
        for r, run in enumerate(obj):
            _expect(isinstance(run, dict), path, f"run {r} is a {type(run).__name__}, not a dict")
            for i, entry in run.items():
                _expect(
                    isinstance(entry, dict) and {"query", "northing", "easting"} <= set(entry),
                    path, f"run {r} entry {i} lacks 'query', 'northing' or 'easting'",
                )
                _expect(
                    isinstance(entry["query"], str) and _is_number(entry["northing"])
                    and _is_number(entry["easting"]),
                    path, f"run {r} entry {i}: 'query' must be a path and 'northing', "
                          "'easting' numbers",
                )
    for r, run in enumerate(database):
        _expect(bool(run), database_path, f"run {r} is empty")
    _expect(len(database) == len(queries), query_path,
            f"{len(queries)} runs, but the database pickle has {len(database)}")
    for n, run in enumerate(queries):
        for i, entry in run.items():
            for m in range(len(database)):
                if m == n or m not in entry:
                    continue
                positives = entry[m]
                _expect(isinstance(positives, (list, tuple, np.ndarray)), query_path,
                        f"run {n} query {i}: positives in run {m} are a "
                        f"{type(positives).__name__}, not a list")
                _expect(
                    all(isinstance(p, (int, np.integer)) and 0 <= p < len(database[m])
                        for p in positives),
                    query_path, f"run {n} query {i}: positives in run {m} out of range",
                )
    return database, queries


def write_cross_run_pickles(
    database_path: str | Path, query_path: str | Path,
    database: list[dict[int, dict]], queries: list[dict[int, dict]],
) -> None:
    safe_dump(database, database_path)
    safe_dump(queries, query_path)


def read_insession_pickle(path: str | Path) -> dict[int, dict]:
    """The released code's in-session (MulRan) pickle: `{i: {query, northing, easting, timestamp,
    tt, revisit}}`; only query, northing, easting and timestamp are needed."""
    path = Path(path)
    obj = safe_load(path)
    _expect(isinstance(obj, dict) and obj, path, "expected a non-empty dict of scans")
    for i, entry in obj.items():
        _expect(
            isinstance(entry, dict) and {"query", "northing", "easting", "timestamp"} <= set(entry),
            path, f"scan {i} lacks 'query', 'northing', 'easting' or 'timestamp'",
        )
    return obj


def write_insession_pickle(path: str | Path, scans: dict[int, dict]) -> None:
    safe_dump(scans, path)


def is_insession_pickle(path: str | Path) -> bool:
    """In-session pickles are a dict of scans with timestamps; cross-run ones a list of runs."""
    obj = safe_load(path)
    return isinstance(obj, dict) and all(
        isinstance(e, dict) and "timestamp" in e for e in list(obj.values())[:5]
    )


# --------------------------------------------------------------------------- training pickles
TrainingLayout = Literal["minkloc", "pointnetvlad"]


def read_training_pickle(path: str | Path) -> dict[int, TrainingTuple]:
    """Either training layout, as `TrainingTuple`s indexed 0..N-1.

    PointNetVLAD's `{'query', 'positives', 'negatives'}` entries become tuples whose non-negatives
    are every index not listed as a negative (so they include the anchor and its positives).
    """
    path = Path(path)
    obj = safe_load(path)
    _expect(isinstance(obj, dict) and obj, path, "expected a non-empty dict of training tuples")
    n = len(obj)
    _expect(sorted(obj) == list(range(n)), path, "keys are not the indices 0..N-1")
    out: dict[int, TrainingTuple] = {}
    for i in range(n):
        entry = obj[i]
        if isinstance(entry, TrainingTuple):
            t = TrainingTuple(
                id=int(entry.id), timestamp=int(entry.timestamp),
                rel_scan_filepath=str(entry.rel_scan_filepath),
                positives=np.sort(np.asarray(entry.positives, np.int64)),
                non_negatives=np.sort(np.asarray(entry.non_negatives, np.int64)),
                position=np.asarray(entry.position, np.float64),
            )
        elif isinstance(entry, dict) and {"query", "positives", "negatives"} <= set(entry):
            negatives = np.asarray(entry["negatives"], np.int64)
            t = TrainingTuple(
                id=i, timestamp=_timestamp_from_path(entry["query"]),
                rel_scan_filepath=str(entry["query"]),
                positives=np.sort(np.asarray(entry["positives"], np.int64)),
                non_negatives=np.setdiff1d(np.arange(n), negatives),
                position=np.array([entry.get("northing", np.nan), entry.get("easting", np.nan)],
                                  np.float64),
            )
        else:
            raise DataFormatError(f"{path}: entry {i} is neither a TrainingTuple nor a "
                                  "{'query', 'positives', 'negatives'} dict")
        for name in ("positives", "non_negatives"):
            idx = getattr(t, name)
            _expect(idx.size == 0 or (idx.min() >= 0 and idx.max() < n), path,
                    f"entry {i}: {name} out of range 0..{n - 1}")
        out[i] = t
    return out


def _timestamp_from_path(rel_path: str) -> int:
    stem = Path(rel_path).stem
    return int(stem) if stem.isdigit() else -1


def write_training_pickle(
    path: str | Path, tuples: dict[int, TrainingTuple], layout: TrainingLayout = "minkloc"
) -> None:
    """Write training tuples in MinkLoc3D's layout or PointNetVLAD's original one."""
    obj: dict[int, Any]
    if layout == "minkloc":
        obj = tuples
    elif layout == "pointnetvlad":
        n = len(tuples)
        obj = {
            i: {
                "query": t.rel_scan_filepath,
                "positives": [int(p) for p in t.positives],
                "negatives": [int(j) for j in np.setdiff1d(np.arange(n), t.non_negatives)],
            }
            for i, t in tuples.items()
        }
    else:
        raise ValueError(f"unknown training layout {layout!r}")
    safe_dump(obj, path)

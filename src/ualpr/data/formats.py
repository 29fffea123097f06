"""The real benchmarks' on-disk formats: submaps, location CSVs, evaluation and training pickles.

Every reader validates what it reads and raises `DataFormatError` naming the file and the problem;
every writer writes atomically and in the exact layout the original tools read (REFERENCE.md).
"""

from __future__ import annotations

import io
import math
import os
import re
import warnings
import zipfile
import zlib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np

from ualpr.data.safe_pickle import TrainingTuple, safe_dump, safe_load
from ualpr.errors import DataFormatError
from ualpr.fileio import (
    atomic_path,
    read_csv_rows,
    read_regular_file,
    regular_file_size,
    write_text_atomic,
)

POINTS_PER_SUBMAP = 4096
BIN_BYTES = POINTS_PER_SUBMAP * 3 * 8
MAX_ARRAY_BYTES = 1 << 30  # one submap or raw scan file; real ones are well under 10 MB
MAX_DESCRIPTOR_BYTES = 16 << 30  # one array of a descriptor file (uncompressed)
MAX_COORDINATE_M = 1e9  # positions beyond this are not on Earth in any projection
INT64 = (-(1 << 63), 1 << 63)


# --------------------------------------------------------------------------- .npy arrays
_KIND_WORDS = {"b": "bool", "i": "int", "u": "unsigned int", "f": "float", "c": "complex",
               "U": "string", "S": "string"}


def parse_npy(data: bytes, source: str, kinds: str = "biuf") -> np.ndarray:
    """An array from the bytes of a `.npy` file, checked before anything is allocated: the
    header must describe a plain dtype of one of `kinds` (never Python objects) and exactly as
    many bytes as follow it."""
    f = io.BytesIO(data)
    try:
        with warnings.catch_warnings():  # numpy warns about odd (Python 2 style) headers
            warnings.simplefilter("ignore")
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
            elif version == (2, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
            else:
                raise DataFormatError(f"{source}: .npy format version {version} is not "
                                      "supported")
    except DataFormatError:
        raise
    except Exception as exc:  # noqa: BLE001 - numpy's header parser on hostile bytes
        detail = str(exc).splitlines()[0][:200] if str(exc) else type(exc).__name__
        raise DataFormatError(f"{source}: not a readable .npy array ({detail})") from None
    if dtype.hasobject:
        raise DataFormatError(f"{source}: the array holds Python objects, which are never "
                              "unpickled; save it as a numeric array")
    if dtype.kind not in kinds or dtype.fields is not None or dtype.subdtype is not None:
        words = sorted({_KIND_WORDS[k] for k in kinds})
        raise DataFormatError(f"{source}: must be {' or '.join(words)}, found {dtype}")
    count = math.prod(shape)
    offset = f.tell()
    if len(data) - offset != count * dtype.itemsize:
        raise DataFormatError(f"{source}: the header promises {shape} x {dtype} = "
                              f"{count * dtype.itemsize} bytes, the file holds "
                              f"{len(data) - offset} (truncated or not a .npy file)")
    flat = np.frombuffer(data, dtype=dtype, count=count, offset=offset)
    return flat.reshape(shape, order="F" if fortran else "C").copy(order="K")  # writable


def read_npy(path: str | Path, what: str = "array", kinds: str = "biuf",
             max_bytes: int = MAX_ARRAY_BYTES) -> np.ndarray:
    """A `.npy` file's array (see `parse_npy`), its size checked with stat before reading."""
    path = Path(path)
    return parse_npy(read_regular_file(path, max_bytes, what), str(path), kinds)


def read_npz(path: str | Path, kinds: Mapping[str, str],
             max_bytes: int = MAX_DESCRIPTOR_BYTES) -> dict[str, np.ndarray]:
    """The arrays named in `kinds` ({name: dtype kinds}) that an `.npz` archive holds, each
    checked like a `.npy` file; the members' sizes are read from the archive's directory before
    anything is inflated (a small file cannot claim gigabytes unnoticed)."""
    path = Path(path)
    regular_file_size(path, "descriptor file", max_bytes)
    try:
        with zipfile.ZipFile(path) as archive:
            members = {i.filename.removesuffix(".npy"): i for i in archive.infolist()}
            out = {}
            for name, kind in kinds.items():
                info = members.get(name)
                if info is None:
                    continue
                if info.file_size > max_bytes:
                    raise DataFormatError(f"{path}: '{name}' is {info.file_size} bytes "
                                          f"uncompressed, more than {max_bytes}")
                with archive.open(info) as f:
                    data = f.read(info.file_size + 1)
                out[name] = parse_npy(data, f"{path}: '{name}'", kind)
            out["__files__"] = np.array(sorted(members), dtype=str)
            return out
    except DataFormatError:
        raise
    except (zipfile.BadZipFile, zipfile.LargeZipFile, zlib.error, OSError, EOFError, ValueError,
            NotImplementedError, RuntimeError) as exc:
        # zlib / zipfile on a corrupt archive: bad CRC, unknown compression, truncation, ...
        raise DataFormatError(f"{path}: not a readable .npz archive "
                              f"({type(exc).__name__}: {str(exc)[:200]})") from None


# --------------------------------------------------------------------------- submaps
def read_pointnetvlad_bin(path: str | Path) -> np.ndarray:
    """A PointNetVLAD submap: headerless little-endian float64, exactly 4096 x 3, in [-1, 1]."""
    path = Path(path)
    data = read_regular_file(path, BIN_BYTES, "submap file", exact=BIN_BYTES,
                             layout=" (4096 x 3 float64)")  # the size from stat, before reading
    points = np.frombuffer(data, dtype="<f8").reshape(POINTS_PER_SUBMAP, 3)
    _check_coordinates(path, points)
    return points.astype(np.float64)


def _check_coordinates(path: Path, xyz: np.ndarray) -> None:
    if not np.isfinite(xyz).all():
        raise DataFormatError(f"{path}: submap holds NaN or infinite coordinates")
    if xyz.size and np.abs(xyz).max() > MAX_COORDINATE_M:  # float32 would make them inf
        raise DataFormatError(f"{path}: submap holds coordinates beyond "
                              f"{MAX_COORDINATE_M:g}")


def write_pointnetvlad_bin(path: str | Path, points: np.ndarray) -> None:
    points = np.asarray(points)
    if points.shape != (POINTS_PER_SUBMAP, 3):
        raise ValueError(f"{path}: a PointNetVLAD submap is 4096 x 3, got {points.shape}")
    with atomic_path(path) as tmp:
        tmp.write_bytes(points.astype("<f8").tobytes())


def read_mulran_npy(path: str | Path) -> np.ndarray:
    """A MulRan-style submap: `.npy` float array of N x 3 or N x 4 (x, y, z[, reflectance])."""
    path = Path(path)
    points = read_npy(path, "submap file", kinds="biuf")
    if points.ndim != 2 or points.shape[1] not in (3, 4) or points.shape[0] == 0:
        raise DataFormatError(f"{path}: expected an N x 3 or N x 4 array, found {points.shape}")
    if not np.issubdtype(points.dtype, np.floating):
        raise DataFormatError(f"{path}: expected a float array, found {points.dtype}")
    _check_coordinates(path, points[:, :3])
    return points.astype(np.float64)


def write_mulran_npy(path: str | Path, points: np.ndarray) -> None:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] not in (3, 4):
        raise ValueError(f"{path}: a MulRan-style submap is N x 3 or N x 4, got {points.shape}")
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.save(f, points, allow_pickle=False)


class SubmapPoints(NamedTuple):
    """A submap's x, y, z as stored (float64, (N, 3)), and whether they are already on the
    PointNetVLAD scale ([-1, 1], `.bin`) or in metres / kilometres (MulRan-style `.npy`)."""

    xyz: np.ndarray
    network_scale: bool


def read_submap(path: str | Path) -> SubmapPoints:
    """A submap in either format, by its suffix: the one place that knows the suffixes."""
    path = Path(path)
    if path.suffix == ".bin":
        return SubmapPoints(read_pointnetvlad_bin(path), True)
    if path.suffix == ".npy":
        return SubmapPoints(read_mulran_npy(path)[:, :3], False)
    raise DataFormatError(f"{path}: unknown submap format (expected .bin or .npy)")


def load_submap_xyz(path: str | Path) -> np.ndarray:
    """The x, y, z of a submap in either format, as float32 (N, 3), exactly as stored."""
    return read_submap(path).xyz.astype(np.float32)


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
    """`timestamp,northing,easting` CSV (PointNetVLAD / NUS); extra columns are ignored.

    Every field is checked before it is converted: an integer timestamp that fits int64 (a
    decimal like `1.4e15` is taken as an integer), finite positions within 1e9 m."""
    path = Path(path)
    rows = read_csv_rows(path, "location CSV")
    header = [h.strip() for h in (rows[0] if rows else [])]
    needed = ("timestamp", "northing", "easting")
    missing = [c for c in needed if c not in header]
    if missing:
        raise DataFormatError(f"{path}: missing column(s) {', '.join(missing)} "
                              f"(header {_clip(str(header))})")
    cols = [header.index(c) for c in needed]
    ts, no, ea = [], [], []
    for line_no, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) <= max(cols):
            raise DataFormatError(f"{path}: line {line_no}: {len(row)} fields, the header has "
                                  f"{len(header)}")
        t = parse_int64(row[cols[0]])
        if t is None:
            raise DataFormatError(f"{path}: line {line_no}: timestamp {_clip(row[cols[0]])!r} "
                                  "is not an integer within int64")
        ts.append(t)
        for out, col, name in ((no, cols[1], "northing"), (ea, cols[2], "easting")):
            v = parse_coordinate(row[col])
            if v is None:
                raise DataFormatError(f"{path}: line {line_no}: {name} {_clip(row[col])!r} is "
                                      f"not a finite number within {MAX_COORDINATE_M:g} m")
            out.append(v)
    return Locations(np.array(ts, np.int64), np.array(no, np.float64), np.array(ea, np.float64))


_INT_TEXT = re.compile(r"^[+-]?[0-9]{1,19}$")


def parse_int64(text: str) -> int | None:
    """An integer that fits int64 from text (`123`, or a decimal `1.4e15`), else None."""
    t = text.strip()
    if _INT_TEXT.match(t):
        v = int(t)
        return v if INT64[0] <= v < INT64[1] else None
    if len(t) > 64:
        return None
    try:
        f = float(t)
    except ValueError:
        return None
    if not math.isfinite(f) or not INT64[0] <= f < INT64[1]:
        return None
    return int(f)


def parse_coordinate(text: str) -> float | None:
    """A finite position in metres (|v| <= 1e9) from text, else None."""
    t = text.strip()
    if len(t) > 64:
        return None
    try:
        v = float(t)
    except ValueError:
        return None
    return v if math.isfinite(v) and abs(v) <= MAX_COORDINATE_M else None


def _clip(text: str, limit: int = 80) -> str:
    text = text.encode("ascii", "backslashreplace").decode("ascii")
    text = "".join(c if c.isprintable() else " " for c in text)
    return text if len(text) <= limit else text[:limit] + "..."


def write_locations_csv(path: str | Path, locations: Locations) -> None:
    lines = ["timestamp,northing,easting"]
    lines += [
        f"{int(t)},{float(n)!r},{float(e)!r}"
        for t, n, e in zip(locations.timestamps, locations.northing, locations.easting)
    ]
    write_text_atomic(path, "\n".join(lines) + "\n")


# --------------------------------------------------------------------------- evaluation pickles
# The readers check every field before using it (types, finite numbers, indices in range): the
# pickles come from strangers, and a bad one must fail here, in one line naming the file, not in
# `sorted()` of mixed keys or `np.asarray` of a 30-digit index three modules later.
def _expect(cond: bool, path: Path, what: str) -> None:
    if not cond:
        raise DataFormatError(f"{path}: {what}")


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(
        value, (bool, np.bool_))


def _is_index(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def _finite(value: Any, bound: float = MAX_COORDINATE_M) -> bool:
    """A finite number (not a bool) of magnitude at most `bound`."""
    if not _is_number(value):
        return False
    try:
        v = float(value)
    except OverflowError:  # an int too large for a float
        return False
    return math.isfinite(v) and abs(v) <= bound


def check_rel_path(value: Any, path: Path, where: str) -> str:
    """A submap path as the pickles hold it: a non-empty string the file system can name."""
    _expect(isinstance(value, str) and 0 < len(value) <= 4096, path,
            f"{where}: the submap path must be a non-empty string, found {_clip(repr(value))}")
    try:
        ok = "\0" not in value and bool(os.fsencode(value))
    except UnicodeEncodeError:
        ok = False
    _expect(ok, path, f"{where}: the submap path {_clip(value)!r} is not a usable file name")
    return value


def _index_keys(obj: dict, path: Path, what: str, contiguous: bool) -> None:
    bad = next((k for k in obj if not _is_index(k)), None)
    _expect(bad is None, path, f"{what}: keys must be integers, found {_clip(repr(bad))}")
    if contiguous:
        _expect(sorted(int(k) for k in obj) == list(range(len(obj))), path,
                f"{what}: keys are not the indices 0..N-1")


def _indices(value: Any, n: int, path: Path, where: str) -> np.ndarray:
    """Sorted-or-not integer indices into something of length `n`, as int64."""
    if isinstance(value, np.ndarray):
        ok = value.ndim == 1 and value.dtype.kind in "iu"
        items = value.tolist() if ok else []
    else:
        ok = isinstance(value, (list, tuple)) and all(_is_index(v) for v in value)
        items = list(value) if ok else []
    _expect(ok, path, f"{where}: expected a list of integer indices, found "
            f"{type(value).__name__}")
    bad = next((v for v in items if not 0 <= v < n), None)
    _expect(bad is None, path, f"{where}: index {_clip(str(bad))} out of range 0..{n - 1}")
    return np.array(items, np.int64).reshape(-1)


def _check_place(entry: Any, path: Path, where: str, timestamp: bool = False) -> None:
    keys = ("query", "northing", "easting") + (("timestamp",) if timestamp else ())
    _expect(isinstance(entry, dict) and set(keys) <= set(entry), path,
            f"{where} lacks {', '.join(repr(k) for k in keys[:-1])} or {keys[-1]!r}")
    check_rel_path(entry["query"], path, where)
    for key in ("northing", "easting"):
        _expect(_finite(entry[key]), path, f"{where}: 'northing' and 'easting' must be finite "
                f"numbers (|v| <= {MAX_COORDINATE_M:g} m), found {key} = "
                f"{_clip(repr(entry[key]))}")
    if timestamp:
        _expect(_finite(entry["timestamp"], 1e15), path,
                f"{where}: 'timestamp' must be a finite number of seconds, found "
                f"{_clip(repr(entry['timestamp']))}")


def _looks_insession(obj: Any) -> bool:
    """A dict of scans with timestamps: what an in-session pickle is (a mistaken option)."""
    return isinstance(obj, dict) and bool(obj) and all(
        isinstance(e, dict) and "timestamp" in e for e in list(obj.values())[:5])


def _looks_cross_run(obj: Any) -> bool:
    """A list of runs of submaps: what a cross-run pickle is (a mistaken option)."""
    return isinstance(obj, list) and bool(obj) and all(
        isinstance(run, dict) and all(isinstance(e, dict) and "query" in e
                                      for e in list(run.values())[:5]) for run in obj[:3])


def read_cross_run_pickles(
    database_path: str | Path, query_path: str | Path
) -> tuple[list[dict[int, dict]], list[dict[int, dict]]]:
    """The PointNetVLAD evaluation pickles: one dict per run, validated against each other."""
    database_path, query_path = Path(database_path), Path(query_path)
    database, queries = safe_load(database_path), safe_load(query_path)
    for path, obj in ((database_path, database), (query_path, queries)):
        _expect(not _looks_insession(obj), path,
                "an in-session (MulRan-style) pickle, a dict of scans, not a cross-run set's "
                "list of runs: evaluate it with --insession-pickle")
        _expect(isinstance(obj, list) and bool(obj), path,
                "expected a non-empty list with one dict per run")
        for r, run in enumerate(obj):
            _expect(isinstance(run, dict), path, f"run {r} is a {type(run).__name__}, not a dict")
            _index_keys(run, path, f"run {r}", contiguous=path == database_path)
            for i, entry in run.items():
                _check_place(entry, path, f"run {r} entry {i}")
    for r, run in enumerate(database):
        _expect(bool(run), database_path, f"run {r} is empty")
    _expect(len(database) == len(queries), query_path,
            f"{len(queries)} runs, but the database pickle has {len(database)}")
    for n, run in enumerate(queries):
        for i, entry in run.items():
            for m in range(len(database)):
                if m == n or m not in entry:
                    continue
                _expect(isinstance(entry[m], (list, tuple, np.ndarray)), query_path,
                        f"run {n} query {i}: positives in run {m} are a "
                        f"{type(entry[m]).__name__}, not a list")
                _indices(entry[m], len(database[m]), query_path,
                         f"run {n} query {i}: positives in run {m}")
    return database, queries


def write_cross_run_pickles(
    database_path: str | Path, query_path: str | Path,
    database: list[dict[int, dict]], queries: list[dict[int, dict]],
) -> None:
    safe_dump(database, database_path)
    safe_dump(queries, query_path)


def read_insession_pickle(path: str | Path) -> dict[int, dict]:
    """The released code's in-session (MulRan) pickle: `{i: {query, northing, easting, timestamp,
    tt, revisit}}`; only query, northing, easting and timestamp are needed (and checked). ualpr
    adds an optional `yaw` (the heading, radians), which other tools ignore."""
    path = Path(path)
    obj = safe_load(path)
    _expect(not _looks_cross_run(obj), path,
            "a cross-run (PointNetVLAD-style) pickle, a list of runs, not an in-session dict "
            "of scans: evaluate it with --database-pickle and its _query pickle")
    _expect(isinstance(obj, dict) and obj, path, "expected a non-empty dict of scans")
    _index_keys(obj, path, "the scans", contiguous=False)
    for i, entry in obj.items():
        _check_place(entry, path, f"scan {i}", timestamp=True)
        if "yaw" in entry:
            _expect(_finite(entry["yaw"], 10.0), path, f"scan {i}: 'yaw' must be a finite "
                    f"heading in radians, found {_clip(repr(entry['yaw']))}")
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
    """Either training layout, as `TrainingTuple`s indexed 0..N-1, every field checked.

    PointNetVLAD's `{'query', 'positives', 'negatives'}` entries become tuples whose non-negatives
    are every index not listed as a negative (so they include the anchor and its positives).
    """
    path = Path(path)
    obj = safe_load(path)
    _expect(isinstance(obj, dict) and obj, path, "expected a non-empty dict of training tuples")
    _index_keys(obj, path, "the training tuples", contiguous=True)
    n = len(obj)
    out: dict[int, TrainingTuple] = {}
    for i in range(n):
        entry = obj[i]
        where = f"entry {i}"
        if isinstance(entry, TrainingTuple):
            for name in ("id", "timestamp"):
                value = getattr(entry, name)
                _expect(_is_index(value) and INT64[0] <= value < INT64[1], path,
                        f"{where}: {name} must be an integer, found {_clip(repr(value))}")
            position = entry.position
            if isinstance(position, np.ndarray):
                position = position.tolist() if position.dtype.kind in "iuf" else None
            _expect(isinstance(position, (list, tuple)) and len(position) == 2
                    and all(_finite(v) for v in position), path,
                    f"{where}: position must be two finite numbers (northing, easting)")
            t = TrainingTuple(
                id=int(entry.id), timestamp=int(entry.timestamp),
                rel_scan_filepath=check_rel_path(entry.rel_scan_filepath, path, where),
                positives=np.sort(_indices(entry.positives, n, path, f"{where}: positives")),
                non_negatives=np.sort(_indices(entry.non_negatives, n, path,
                                               f"{where}: non_negatives")),
                position=np.asarray(position, np.float64),
            )
        elif isinstance(entry, dict) and {"query", "positives", "negatives"} <= set(entry):
            negatives = _indices(entry["negatives"], n, path, f"{where}: negatives")
            position = [entry.get(k, np.nan) for k in ("northing", "easting")]
            _expect(all(v is np.nan or _finite(v) for v in position), path,
                    f"{where}: 'northing' and 'easting' must be finite numbers")
            query = check_rel_path(entry["query"], path, where)
            t = TrainingTuple(
                id=i, timestamp=_timestamp_from_path(query), rel_scan_filepath=query,
                positives=np.sort(_indices(entry["positives"], n, path, f"{where}: positives")),
                non_negatives=np.setdiff1d(np.arange(n), negatives),
                position=np.array(position, np.float64),
            )
        else:
            raise DataFormatError(f"{path}: entry {i} is neither a TrainingTuple nor a "
                                  "{'query', 'positives', 'negatives'} dict")
        out[i] = t
    return out


def _timestamp_from_path(rel_path: str) -> int:
    value = parse_int64(Path(rel_path).stem) if Path(rel_path).stem.isascii() else None
    return -1 if value is None or not Path(rel_path).stem.isdigit() else value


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

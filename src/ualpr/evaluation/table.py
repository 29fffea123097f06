"""The per-query table: one row per evaluated (query, database) pairing.

Every metric and figure is computed from this table alone, so results can be recomputed, pooled
across sets or re-analysed without a network. It is a small dataclass of equal-length numpy
columns (no pandas needed) with a lossless CSV form.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from ualpr.errors import DataFormatError
from ualpr.fileio import read_csv_rows, write_text_atomic

ERROR_TYPES = ("correct", "incorrect_match", "no_match")


@dataclass
class QueryTable:
    """Equal-length columns, one entry per evaluated query (and database run, for cross-run).

    `query_run` is -1 for in-session sets (one run against its own past); `first_correct_rank` is
    the 0-based rank of the first correct entry among the top K_max = max(25, Recall@1% K)
    retrieved, -1 if none; `uncertainty` is the method's native one, `uncertainty_similarity`
    minus the (mean) cosine similarity of the top-1 (the released code's score for every method).

    Two columns serve the checks on a result rather than its metrics, and are NaN in tables
    written before they existed: `query_time_s`, the query's timestamp in seconds (in-session
    intervals resample blocks of time), and `query_descriptor_l1`, the L1 norm of the query's
    (member-mean) descriptor (an uncertainty that is only a function of it is degenerate).
    `heading_change_deg`, in-session only: the heading difference to the nearest true match
    (about 180 for a revisit driven in reverse), NaN without one or without headings.
    """

    set_name: np.ndarray
    protocol: np.ndarray
    db_run: np.ndarray
    query_run: np.ndarray
    query_index: np.ndarray
    query_path: np.ndarray
    num_database: np.ndarray
    top1_index: np.ndarray
    top1_path: np.ndarray
    top1_distance_m: np.ndarray
    correct: np.ndarray
    has_true_match: np.ndarray
    first_correct_rank: np.ndarray
    uncertainty: np.ndarray
    uncertainty_similarity: np.ndarray
    error_type: np.ndarray
    query_time_s: np.ndarray | None = field(default=None)
    query_descriptor_l1: np.ndarray | None = field(default=None)
    heading_change_deg: np.ndarray | None = field(default=None)

    def __post_init__(self) -> None:
        n = None
        for f in fields(self):
            kind = _KINDS[f.name]
            value = getattr(self, f.name)
            if value is None:  # an optional column not given: NaN for every row
                value = np.full(len(np.asarray(self.correct).reshape(-1)), np.nan)
            value = np.asarray(value)
            if value.ndim == 0:
                value = value.reshape(1)
            if kind == "str":
                value = value.astype(str)
            elif kind == "bool":
                value = value.astype(bool)
            else:
                value = value.astype(np.int64 if kind == "int" else np.float64)
            if value.ndim != 1:
                raise ValueError(f"column {f.name} must be 1-D, got shape {value.shape}")
            if n is None:
                n = len(value)
            elif len(value) != n:
                raise ValueError(f"column {f.name} has {len(value)} rows, expected {n}")
            setattr(self, f.name, value)
        bad = ~np.isin(self.error_type, ERROR_TYPES)
        if bad.any():
            raise ValueError(f"unknown error_type {self.error_type[bad][0]!r}")

    def __len__(self) -> int:
        return len(self.correct)

    @classmethod
    def columns(cls) -> list[str]:
        return [f.name for f in fields(cls)]

    @classmethod
    def empty(cls) -> QueryTable:
        return cls(**{name: np.zeros(0, _DTYPES[_KINDS[name]]) for name in cls.columns()})

    def select(self, mask: np.ndarray) -> QueryTable:
        """The rows where `mask` is true (or at the given indices)."""
        return QueryTable(**{name: getattr(self, name)[mask] for name in self.columns()})

    def pair_ids(self) -> np.ndarray:
        """An integer id per (db_run, query_run) pairing, 0..num_pairs-1 in sorted pair order."""
        if len(self) == 0:
            return np.zeros(0, np.int64)
        keys = np.stack([self.db_run, self.query_run], axis=1)
        _, inverse = np.unique(keys, axis=0, return_inverse=True)
        return inverse.reshape(-1).astype(np.int64)

    # ------------------------------------------------------------------ CSV
    def to_csv(self, path: str | Path) -> None:
        """Write the table as CSV (header = column names), atomically; floats round-trip exactly."""
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        names = self.columns()
        writer.writerow(names)
        cols = [getattr(self, name).tolist() for name in names]
        writer.writerows(zip(*cols, strict=True))
        write_text_atomic(path, buf.getvalue())

    @classmethod
    def from_csv(cls, path: str | Path) -> QueryTable:
        """Read a table written by `to_csv`; a missing column or a bad value: DataFormatError."""
        path = Path(path)
        rows = read_csv_rows(path, "per-query table")  # refused before reading if not a file
        if not rows:
            raise DataFormatError(f"{path}: empty file, expected a header")
        header, body = rows[0], [r for r in rows[1:] if r]
        missing = [c for c in cls.columns() if c not in header and c not in _OPTIONAL]
        if missing:
            raise DataFormatError(f"{path}: missing column(s) {', '.join(missing)}")
        data = {}
        for name in cls.columns():
            if name not in header:
                continue  # an optional column of a table written before it existed
            j = header.index(name)
            kind = _KINDS[name]
            try:
                raw = [r[j] for r in body]
                if kind == "bool":
                    lowered = [v.strip().lower() for v in raw]
                    if any(v not in _BOOLS for v in lowered):
                        raise ValueError(next(v for v in lowered if v not in _BOOLS))
                    data[name] = np.array([_BOOLS[v] for v in lowered], bool)
                elif kind == "str":
                    data[name] = np.array(raw, dtype=str)
                else:
                    data[name] = np.array(raw if raw else [], dtype=_DTYPES[kind])
            except (ValueError, IndexError, OverflowError) as exc:
                raise DataFormatError(f"{path}: column {name}: bad value ({exc})") from None
        try:
            return cls(**data)
        except ValueError as exc:
            raise DataFormatError(f"{path}: {exc}") from None


_KINDS = {
    "set_name": "str", "protocol": "str", "db_run": "int", "query_run": "int",
    "query_index": "int", "query_path": "str", "num_database": "int", "top1_index": "int",
    "top1_path": "str", "top1_distance_m": "float", "correct": "bool", "has_true_match": "bool",
    "first_correct_rank": "int", "uncertainty": "float", "uncertainty_similarity": "float",
    "error_type": "str", "query_time_s": "float", "query_descriptor_l1": "float",
    "heading_change_deg": "float",
}
_OPTIONAL = {"query_time_s", "query_descriptor_l1", "heading_change_deg"}
_DTYPES = {"str": np.str_, "int": np.int64, "float": np.float64, "bool": bool}
_BOOLS = {"true": True, "false": False, "1": True, "0": False}


def error_types(correct: np.ndarray, has_true_match: np.ndarray) -> np.ndarray:
    """'correct', 'incorrect_match' (a true match exists, top-1 wrong) or 'no_match'."""
    correct, has_true_match = np.asarray(correct, bool), np.asarray(has_true_match, bool)
    out = np.full(len(correct), "incorrect_match", dtype="<U15")
    out[correct] = "correct"
    out[~has_true_match] = "no_match"
    return out


def concat(tables: list[QueryTable]) -> QueryTable:
    """Rows of several tables, in order (e.g. every set of a benchmark, for pooled metrics)."""
    if not tables:
        return QueryTable.empty()
    return QueryTable(**{
        name: np.concatenate([getattr(t, name) for t in tables]) for name in QueryTable.columns()
    })

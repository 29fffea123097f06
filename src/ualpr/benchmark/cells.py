"""The cells of a benchmark output folder: every (training set, method, test set) with its
metrics, its paired bootstrap replicates and the degeneracy check of its native uncertainty.

Everything is read from `OUT/results/<train>/<method>/<set>/{metrics.json, queries.csv}`, so the
report, `results.json` and `ualpr combine` (over the folders of several seeds) agree by
construction and need no network.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ualpr.errors import DataFormatError
from ualpr.evaluation.bootstrap import BootstrapOptions, Resampler, replicates
from ualpr.evaluation.degeneracy import check_uncertainty
from ualpr.evaluation.table import QueryTable
from ualpr.report.tables import CellResult

Checks = dict[tuple[str, str, str], dict[str, Any]]


def result_dir(out: Path, train_set: str, method: str, test_set: str) -> Path:
    return Path(out) / "results" / train_set / method / test_set


def read_query_table(out: Path, train_set: str, method: str, test_set: str) -> QueryTable:
    return QueryTable.from_csv(result_dir(out, train_set, method, test_set) / "queries.csv")


def read_metrics(out: Path, train_set: str, method: str, test_set: str) -> dict[str, float]:
    """A cell's metrics.json as numbers (undefined metrics, stored as null, become NaN)."""
    path = result_dir(out, train_set, method, test_set) / "metrics.json"
    try:
        metrics = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DataFormatError(f"{path}: cannot read ({exc})") from None
    return {k: (math.nan if v is None else v) for k, v in metrics.items()
            if isinstance(v, (int, float)) or v is None}


def load_cells(
    out: Path, methods: Mapping[str, Sequence[str]], test_sets: Sequence[str],
    novel: Callable[[str, str], bool], options: BootstrapOptions, baseline: str,
    per_set: Mapping[str, BootstrapOptions] | None = None,
) -> tuple[list[CellResult], Checks]:
    """The cells of `methods[train_set]` on `test_sets`, with replicates from one paired
    resampler per (training set, test set), built on the baseline's table (else the first),
    with `options` or a set's own (`per_set`)."""
    cells: list[CellResult] = []
    checks: Checks = {}
    for train_set, names in methods.items():
        for test_set in test_sets:
            tables = {m: read_query_table(out, train_set, m, test_set) for m in names}
            reference = tables.get(baseline, next(iter(tables.values())))
            own = (per_set or {}).get(test_set, options)
            resampler = Resampler(reference, own) if own.resamples else None
            for method, table in tables.items():
                reps = replicates(table, resampler) if resampler is not None else {}
                cells.append(CellResult(train_set, method, test_set, novel(train_set, test_set),
                                        read_metrics(out, train_set, method, test_set), reps))
                checks[(train_set, method, test_set)] = check_uncertainty(table).as_dict()
    return cells, checks


def set_summaries(out: Path, train_set: str, method: str, test_sets: Sequence[str],
                  ) -> dict[str, dict[str, Any]]:
    """What each test set holds, from one method's per-query tables (the same queries for
    every method): rows, distinct queries, and how many have a true match."""
    summary: dict[str, dict[str, Any]] = {}
    for name in test_sets:
        t = read_query_table(out, train_set, method, name)
        distinct = (len(np.unique(np.stack([t.query_run, t.query_index], axis=1), axis=0))
                    if len(t) else 0)
        protocol = "in-session" if len(t) and t.protocol[0] == "insession" else "cross-run"
        summary[name] = {"protocol": protocol, "rows": len(t), "queries": distinct,
                         "with_true_match": int(t.has_true_match.sum()),
                         "no_match": int((~t.has_true_match).sum())}
    return summary

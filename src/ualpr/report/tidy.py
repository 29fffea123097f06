"""`tables/tidy.csv`: every number of the report in one long table, one row per training set x
method x test set x metric, for plotting and statistics tools that want tidy data.

The wide CSVs beside it are laid out like the paper's tables; this one is laid out for code.
A value, bound or verdict that does not apply is an empty cell, never the text `nan`.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Sequence

from ualpr.methods import display_name
from ualpr.report.tables import (
    CLOSURE_METRICS,
    DIRECTION_METRICS,
    ERROR_TYPE_METRICS,
    TABLE1_METRICS,
    CellIndex,
    CellResult,
    Estimate,
)

COLUMNS = ("trained_on", "method", "method_name", "test_set", "novel", "metric", "value", "lo",
           "hi", "diff_lo", "diff_hi", "verdict", "unit", "resampling_units")
# +1 higher is better, -1 lower: the metrics a verdict against the baseline is drawn for.
DIRECTIONS = {key: d for table in (TABLE1_METRICS, ERROR_TYPE_METRICS, CLOSURE_METRICS,
                                   DIRECTION_METRICS) for key, _, d in table}
DIRECTIONS.update({f"{key}_similarity": d for key, d in list(DIRECTIONS.items())
                   if not key.startswith("recall")})
MEANS = {"all": "mean of all sets", "novel": "mean of novel sets"}


def unit(metric: str) -> str:
    """What a metric's numbers count: `num_*` counts, `*_m` metres, `*ms_per_query` ms, the
    confidence level a fraction, every rate and area a percentage."""
    if metric.startswith("num_"):
        return "count"
    if metric.endswith("_m"):
        return "m"
    if metric.endswith("ms_per_query"):
        return "ms"
    return "fraction" if metric == "confidence_level" else "%"


def _number(value: float) -> str:
    return "" if value is None or not math.isfinite(value) else f"{value:.6g}"


def _row(env: str, method: str, test_set: str, novel: object, metric: str, e: Estimate,
         units: int | None) -> list[str]:
    verdict = "" if not math.isfinite(e.diff_lo) or e.few_units else str(e.verdict)
    return [env, method, display_name(method), test_set, "" if novel is None else str(novel),
            metric, _number(e.value), _number(e.lo), _number(e.hi), _number(e.diff_lo),
            _number(e.diff_hi), verdict, unit(metric), "" if units is None else str(units)]


def tidy_csv(cells: Sequence[CellResult], test_sets: Sequence[str], baseline: str,
             runtimes: Sequence[dict] = (), level: float = 0.95) -> str:
    """Every cell's metrics (with their intervals, and against `baseline` the paired interval
    and verdict where the metric has a direction), their means over all and over the novel
    sets, and every method's ms per query (test set empty)."""
    index = CellIndex(cells)
    compare = baseline if baseline in index.methods else None
    rows: list[list[str]] = []
    for env in index.train_envs:
        for method in index.methods:
            for ts in test_sets:
                cell = index.get(env, method, ts)
                if cell is None:
                    continue
                for key, value in cell.metrics.items():
                    if key.startswith("bootstrap_") or not isinstance(value, (int, float)):
                        continue
                    e = (index.cell(env, method, ts, key, DIRECTIONS[key], compare, level)
                         if key in DIRECTIONS else Estimate(float(value)))
                    rows.append(_row(env, method, ts, cell.novel, key, e, index.units([ts])))
            novel = [ts for ts in test_sets if (c := index.get(env, method, ts)) and c.novel]
            for which, sets in (("all", list(test_sets)), ("novel", novel)):
                if not sets:
                    continue
                for key, _, direction in TABLE1_METRICS:
                    for name in dict.fromkeys((key, key if key == "recall@1"
                                               else f"{key}_similarity")):
                        e = index.average_cell(env, method, sets, name, direction, compare,
                                               level)
                        rows.append(_row(env, method, MEANS[which], which == "novel", name, e,
                                         index.units(sets)))
    for r in runtimes:
        name = str(r.get("name", r["method"]))
        e = Estimate(float(r["ms_per_query"]), float(r.get("ms_per_query_p25", math.nan)),
                     float(r.get("ms_per_query_p75", math.nan)))
        rows.append(["", name, display_name(name), "", "", "ms_per_query", _number(e.value),
                     _number(e.lo), _number(e.hi), "", "", "", "ms", ""])
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(COLUMNS)
    writer.writerows(rows)
    return buf.getvalue()

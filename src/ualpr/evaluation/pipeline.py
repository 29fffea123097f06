"""One evaluation pipeline, from a set to the files a user opens.

    set -> embeddings + matcher (a method, or a descriptor file) -> the set's protocol
        -> per-query table -> metrics and bootstrap intervals
        -> metrics.json, queries.csv, config.json

`ualpr evaluate`, the benchmark and the localiser's calibration all go through `evaluate` and
`write_evaluation`; command modules only parse arguments. Where the embeddings come from is the
caller's business (`ualpr.methods.evaluate` for trained methods and descriptor files).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ualpr import __version__
from ualpr.data.sets import CrossRunSet, EvaluationSet
from ualpr.embeddings import Embeddings
from ualpr.evaluation.bootstrap import BootstrapOptions, summary_intervals
from ualpr.evaluation.metrics import calibrated_ece_band, expected_calibration_error
from ualpr.evaluation.protocols import Matcher, ProtocolOptions, summarize
from ualpr.evaluation.table import QueryTable
from ualpr.fileio import write_text_atomic
from ualpr.provenance import code_hash


@dataclass
class Evaluation:
    """One set evaluated: its per-query table and the numbers of metrics.json."""

    set: EvaluationSet
    table: QueryTable
    summary: dict[str, Any]

    @property
    def protocol(self) -> str:
        return "cross_run" if isinstance(self.set, CrossRunSet) else "insession"


def evaluate(
    s: EvaluationSet, embeddings: Embeddings, paths: list[str], matcher: Matcher | None,
    protocol: ProtocolOptions = ProtocolOptions(),
    bootstrap: BootstrapOptions = BootstrapOptions(), *, exact_database: bool = False,
    error_probability: bool = False,
) -> Evaluation:
    """The set's protocol on embeddings of `paths`, ranked and scored by `matcher` (None: mean
    cosine); `exact_database`: match each query against exactly its own database;
    `error_probability`: the uncertainty is P(top-1 wrong), so its calibration is measured too
    (`ece`: expected calibration error of 1 - U, 15 equal-mass bins, in %; `ece_calibrated_lo`
    / `_hi`: the 95% band a calibrated model with the same predictions would score)."""
    table = protocol.run(s, embeddings, paths, matcher, exact_database=exact_database)
    return evaluation_of(s, table, protocol, bootstrap, error_probability=error_probability)


def evaluation_of(s: EvaluationSet, table: QueryTable,
                  protocol: ProtocolOptions = ProtocolOptions(),
                  bootstrap: BootstrapOptions = BootstrapOptions(), *,
                  error_probability: bool = False) -> Evaluation:
    """The metrics and intervals of a per-query table, however its answers were found (the
    protocol's matcher, or a loop closure's verified ranking)."""
    summary = {"place_radius_m": protocol.place_radius(s), **summarize(table),
               **summary_intervals(table, bootstrap)}
    if error_probability:
        p_correct = 1.0 - table.uncertainty
        summary["ece"] = (expected_calibration_error(table.correct, p_correct)
                          if len(table) else float("nan"))
        lo, hi = calibrated_ece_band(p_correct)
        summary.update(ece_calibrated_lo=lo, ece_calibrated_hi=hi)
    return Evaluation(s, table, summary)


def json_value(value: Any) -> Any:
    """A value as JSON holds it: paths as strings, NaN (an undefined metric) as null."""
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, (list, tuple)):
        return [json_value(v) for v in value]
    if isinstance(value, float) and math.isnan(value):
        return None
    if isinstance(value, (np.integer, np.floating)):
        return json_value(value.item())
    return value


def write_evaluation(out: str | Path, evaluation: Evaluation,
                     arguments: Mapping[str, Any]) -> dict[str, Any]:
    """`queries.csv`, `metrics.json` and `config.json` (the `arguments` that produced them) in
    `out`; returns the metrics as written."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    metrics = {"set": evaluation.set.name, "protocol": evaluation.protocol,
               **{k: json_value(v) for k, v in evaluation.summary.items()}}
    config = {
        "command": "evaluate",
        "ualpr_version": __version__,
        "code": code_hash(),
        "arguments": {k: json_value(v) for k, v in sorted(arguments.items()) if k != "func"},
    }
    evaluation.table.to_csv(out / "queries.csv")
    write_text_atomic(out / "config.json", json.dumps(config, indent=2) + "\n")
    write_text_atomic(out / "metrics.json", json.dumps(metrics, indent=2) + "\n")
    return metrics


SHOWN = ("recall@1", "recall@5", "recall@1%", "auroc", "auer", "auer_released", "aupr",
         "fpr@95tpr")


def summary_lines(evaluation: Evaluation) -> list[str]:
    """The console summary of one evaluation: counts, then every shown metric for the native
    and the similarity-based uncertainty, with their intervals."""
    s, summary = evaluation.set, evaluation.summary
    protocol = "cross-run" if evaluation.protocol == "cross_run" else "in-session"
    lines = [f"{s.name} ({protocol}): {summary['num_queries']} queries, "
             f"{summary['num_pairs']} pairs, {summary['num_no_match']} without a true match"]

    def cell(value: Any) -> str:
        return "n/a" if value is None or (isinstance(value, float) and math.isnan(value)) \
            else f"{value:.2f}"

    def interval(key: str) -> str:
        ci = summary.get(f"{key}_ci")
        if ci is None:
            return ""
        return "[n/a]" if any(v is None or math.isnan(v) for v in ci) else \
            f"[{ci[0]:.1f}, {ci[1]:.1f}]"

    level = summary.get("confidence_level")
    head = f"{round(100 * level)}% CI" if level else ""
    lines.append(f"  {'metric':<14}{'native':>10}{head:>15}{'similarity':>12}{head:>15}")
    for key in SHOWN:
        sim = summary.get(f"{key}_similarity")
        lines.append(f"  {key:<14}{cell(summary[key]):>10}{interval(key):>15}"
                     f"{'' if sim is None else cell(sim):>12}"
                     f"{interval(f'{key}_similarity'):>15}")
    if level:
        unit = (f"blocks of {summary['bootstrap_block_s']:g} s"
                if summary.get("bootstrap_block_s") else "query submaps")
        lines.append(f"  intervals: paired bootstrap, {summary['bootstrap_resamples']} "
                     f"resamples of {summary['bootstrap_units']} {unit}")
    return lines

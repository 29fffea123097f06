"""`OUT/results.json`: every verdict of a benchmark run in one machine-readable file.

Layout (format 1):

    {"format": 1, "code": HASH, "benchmark": NAME, "seed": S, "baseline": METHOD,
     "reference": METHOD | null,
     "bootstrap": {"resamples": 1000, "seed": 0, "block_s": 30.0, "level": 0.95},
     "sets": {TEST_SET: {"protocol": ..., "num_queries": n, "num_no_match": n, ...}},
     "cells": {TRAIN_SET: {METHOD: {TEST_SET: {
         "novel": bool, "recall@1": x, "auroc": x, "auer": x, ... every Table I / II metric,
         "recall@1_ci": [lo, hi], ..., "auroc_vs_standard_ci": [lo, hi],
         "auroc_verdict": +1|0|-1|null (null: fewer than 20 resampling units, no verdict),
         "bootstrap_units": n,
         "degeneracy": {"checked": bool, "degenerate": bool, "reason": str, ...}}}}},
     "averages": {TRAIN_SET: {METHOD: {"all" | "novel": {"recall@1": x, "recall@1_ci": ...,
         "recall@1_vs_standard_ci": ..., "recall@1_vs_ensemble_ci": ... (the reference)}}}},
     "runtime_ms": {METHOD: ms per query}, "machine": "...",
     "step_seconds": {"generate": s, "train": s, "evaluate": s, "runtime": s}}

Undefined numbers are `null`. The demo's file is committed as `docs/results/demo.json`; the README
is rendered from it (`make readme`), and the slow CI run compares a fresh file with it
(`comparable` leaves out what may differ between machines: the code hash and the run times).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ualpr.errors import DataFormatError
from ualpr.evaluation.bootstrap import INTERVAL_METRICS, BootstrapOptions
from ualpr.fileio import write_text_atomic
from ualpr.report.tables import TABLE1_METRICS, CellIndex, CellResult, Estimate

FORMAT = 1
DIRECTION = {**{key: d for key, _, d in TABLE1_METRICS}, "recall@100%precision": +1}
# Everything that may differ between two correct runs of the same code and config.
MACHINE_DEPENDENT = ("code", "runtime_ms", "machine", "step_seconds")
# Metrics of metrics.json kept per cell (beside the interval metrics and their variants).
CELL_METRICS = ("recall@1", "recall@5", "recall@1%", "auroc", "auer", "auer_released", "aupr",
                "ece", "fpr@95tpr", "auroc_incorrect_match", "auer_incorrect_match",
                "auroc_no_match", "auer_no_match", "num_queries", "num_correct",
                "num_incorrect_match", "num_no_match", "recall@1_same_direction",
                "recall@1_reverse", "auroc_same_direction", "auroc_reverse",
                "num_same_direction", "num_reverse", "recall@100%precision")


def _plain(value: Any) -> Any:
    if isinstance(value, (np.floating, np.integer)):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def _interval_keys(suffix: str) -> Iterator[tuple[str, int]]:
    """Each interval metric's key for the native ('') or similarity-based uncertainty: R@1
    does not depend on the uncertainty, everything else does."""
    for key in INTERVAL_METRICS:
        yield (key if key == "recall@1" else key + suffix), DIRECTION[key]


def _intervals(e: Estimate, key: str, compared: bool, baseline: str) -> dict[str, Any]:
    """A cell's interval, and against the baseline the paired interval and the verdict: +1,
    0, -1, or null where the units are too few to rest a verdict on (`tables.MIN_UNITS`)."""
    if not e.has_interval:
        return {}
    out: dict[str, Any] = {f"{key}_ci": [e.lo, e.hi]}
    if compared:
        out[f"{key}_vs_{baseline}_ci"] = [e.diff_lo, e.diff_hi]
        out[f"{key}_verdict"] = None if e.few_units else e.verdict
    return out


def _cell_entry(index: CellIndex, cell: CellResult, baseline: str | None,
                level: float) -> dict[str, Any]:
    entry: dict[str, Any] = {"novel": cell.novel}
    for key in CELL_METRICS:
        for name in (key, f"{key}_similarity"):
            if name in cell.metrics:
                entry[name] = cell.metrics[name]
    compared = baseline is not None and cell.method != baseline
    for suffix in ("", "_similarity"):
        for key, direction in _interval_keys(suffix):
            e = index.cell(cell.train_env, cell.method, cell.test_set, key, direction, baseline,
                           level)
            entry.update(_intervals(e, key, compared, str(baseline)))
    return entry


def _averages(index: CellIndex, train: str, method: str, sets: Sequence[str],
              baseline: str | None, level: float, reference: str | None = None,
              ) -> dict[str, Any]:
    out: dict[str, Any] = {"sets": list(sets), "bootstrap_units": index.units(sets)}
    if not sets:
        return out
    compared = baseline is not None and method != baseline
    for suffix in ("", "_similarity"):
        for key, direction in _interval_keys(suffix):
            e = index.average_cell(train, method, sets, key, direction, baseline, level)
            out[key] = e.value
            out.update(_intervals(e, key, compared, str(baseline)))
    if reference is not None and method not in (reference, baseline):
        for key, direction in _interval_keys(""):  # the paired difference to the reference too
            e = index.average_cell(train, method, sets, key, direction, reference, level)
            if e.has_interval:
                out[f"{key}_vs_{reference}_ci"] = [e.diff_lo, e.diff_hi]
                out[f"{key}_vs_{reference}_verdict"] = None if e.few_units else e.verdict
    return out


def results_document(
    cells: Sequence[CellResult], test_sets: Sequence[str], *, code: str, name: str, seed: int,
    bootstrap: BootstrapOptions, baseline: str, reference: str | None = None,
    checks: Mapping[tuple[str, str, str], Mapping[str, Any]] | None = None,
    sets: Mapping[str, Mapping[str, Any]] | None = None,
    runtime_ms: Mapping[str, float] | None = None, machine: str = "",
    step_seconds: Mapping[str, float] | None = None,
) -> dict[str, Any]:
    """The results.json document of a benchmark's cells (see the module docstring)."""
    checks = checks or {}
    index = CellIndex(cells)
    compare = baseline if baseline in index.methods else None
    doc: dict[str, Any] = {
        "format": FORMAT, "code": code, "benchmark": name, "seed": seed, "baseline": baseline,
        "reference": reference,
        "bootstrap": {"resamples": bootstrap.resamples, "seed": bootstrap.seed,
                      "block_s": bootstrap.block_s, "level": bootstrap.level},
        "sets": dict(sets or {}), "cells": {}, "averages": {},
        "runtime_ms": dict(runtime_ms or {}), "machine": machine,
        "step_seconds": dict(step_seconds or {}),
    }
    for c in cells:
        entry = _cell_entry(index, c, compare, bootstrap.level)
        if (c.train_env, c.method, c.test_set) in checks:
            entry["degeneracy"] = dict(checks[(c.train_env, c.method, c.test_set)])
        doc["cells"].setdefault(c.train_env, {}).setdefault(c.method, {})[c.test_set] = entry
    for train, by_method in doc["cells"].items():
        novel = [s for s in test_sets
                 if any(e.get(s, {}).get("novel") for e in by_method.values())]
        for method in by_method:
            ref = reference if reference in index.methods else None
            doc["averages"].setdefault(train, {})[method] = {
                "all": _averages(index, train, method, test_sets, compare, bootstrap.level,
                                 ref),
                "novel": _averages(index, train, method, novel, compare, bootstrap.level, ref),
            }
    return _plain(doc)


def write_results(path: str | Path, doc: Mapping[str, Any]) -> Path:
    path = Path(path)
    write_text_atomic(path, json.dumps(doc, indent=1, sort_keys=False) + "\n")
    return path


def read_results(path: str | Path) -> dict[str, Any]:
    """A results.json; a missing or malformed file is a `DataFormatError` naming it."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DataFormatError(f"{path}: results file not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataFormatError(f"{path}: not a readable results.json ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT or "cells" not in doc:
        raise DataFormatError(f"{path}: not a results.json of format {FORMAT}")
    return doc


def comparable(doc: Mapping[str, Any]) -> dict[str, Any]:
    """The document without what may differ between correct runs on two machines."""
    return {k: v for k, v in doc.items() if k not in MACHINE_DEPENDENT}


def differences(expected: Any, actual: Any, tolerance: float = 0.0, where: str = "",
                ) -> list[str]:
    """Where two documents differ: numbers by more than `tolerance`, anything else at all."""
    if isinstance(expected, dict) and isinstance(actual, dict):
        out = []
        for key in sorted(set(expected) | set(actual), key=str):
            path = f"{where}/{key}"
            if key not in actual:
                out.append(f"{path}: missing")
            elif key not in expected:
                out.append(f"{path}: unexpected")
            else:
                out += differences(expected[key], actual[key], tolerance, path)
        return out
    if isinstance(expected, list) and isinstance(actual, list) and len(expected) == len(actual):
        return [d for i, (a, b) in enumerate(zip(expected, actual))
                for d in differences(a, b, tolerance, f"{where}[{i}]")]
    numbers = (int, float)
    if (isinstance(expected, numbers) and isinstance(actual, numbers)
            and not isinstance(expected, bool) and not isinstance(actual, bool)):
        if abs(float(expected) - float(actual)) <= tolerance:
            return []
    elif expected == actual:
        return []
    return [f"{where}: {expected!r} -> {actual!r}"]

"""A benchmark's worth of cells in code, as wide as the demo's: every method of the demo plus
verified rows, seven test sets (five novel), paired bootstrap replicates, a run-time row each.
The report's layout tests (first screen, LaTeX page width) use it."""

from __future__ import annotations

import numpy as np

from ualpr.report.tables import CellResult

METHODS = ("standard", "ppe", "stun", "dropout", "ensemble", "distilled", "packed",
           "standard+spread", "standard+margin", "standard+ratio", "standard+zscore",
           "standard+learned", "scancontext", "standard+verify", "scancontext+verify")
SETS = ("oldtown", "suburb", "campus", "riverside", "oldtown_02", "riverside_02",
        "oldtown_avia")
HOME = ("oldtown", "oldtown_02")


def wide_cells(resamples: int = 200) -> list[CellResult]:
    rng = np.random.default_rng(0)
    cells = []
    for ts in SETS:
        noise = {k: rng.normal(0, 2.0, resamples) for k in ("recall@1", "auroc", "auer")}
        for i, method in enumerate(METHODS):
            point = {"recall@1": float(rng.uniform(30, 99)), "auroc": float(rng.uniform(50, 99)),
                     "auer": float(rng.uniform(0.5, 70)), "bootstrap_units": 170.0}
            point["auroc_similarity"], point["auer_similarity"] = point["auroc"] - i, point["auer"]
            reps = {k: point[k] + noise[k] + rng.normal(0, 0.5, resamples) for k in noise}
            reps["auroc_similarity"], reps["auer_similarity"] = reps["auroc"] - i, reps["auer"]
            cells.append(CellResult("oldtown", method, ts, ts not in HOME, point, reps))
    return cells


def runtime_rows() -> list[dict]:
    return [{"method": m, "name": m, "queries_per_s": 1000 / (10.0 + i),
             "ms_per_query": 10.0 + i, "ms_per_query_p25": 9.0 + i, "ms_per_query_p75": 11.0 + i}
            for i, m in enumerate(METHODS)]

"""`ualpr combine`: benchmark tables as mean ± std over seeds, and what it refuses."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from ualpr.benchmark.combine import combine_runs, mean_std
from ualpr.benchmark.runner import run_benchmark
from ualpr.cli import main
from ualpr.errors import ConfigError, UalprError

REPO = Path(__file__).resolve().parents[2]
HEADER = ["trained on", "method", "town R@1", "town AuROC"]


def _run(folder: Path, seed: int, cells: dict[str, tuple[float, float]], name: str = "demo",
         table: str = "table1_native.csv") -> Path:
    (folder / "tables").mkdir(parents=True)
    (folder / "benchmark_config.yaml").write_text(yaml.safe_dump(
        {"name": name, "seed": seed, "methods": {"standard": {}}}))
    with open(folder / "tables" / table, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(HEADER)
        for method, (r1, auroc) in cells.items():
            w.writerow(["town", method, f"{r1:.4f}", "nan" if math.isnan(auroc) else auroc])
    return folder


def _rows(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


def test_cells_are_mean_and_sample_std_over_seeds(tmp_path) -> None:
    values = {"standard": [(80.0, 70.0), (82.0, 74.0), (84.5, 71.0)],
              "ensemble": [(85.0, math.nan), (86.0, 77.0), (90.0, 79.0)]}
    runs = [_run(tmp_path / f"s{s}", s, {m: v[s] for m, v in values.items()}) for s in range(3)]
    written = combine_runs(runs, tmp_path / "out")
    assert [p.name for p in written] == ["table1_native.csv"]
    rows = _rows(tmp_path / "out" / "table1_native.csv")
    assert [(r["trained on"], r["method"]) for r in rows] == [("town", "standard"),
                                                              ("town", "ensemble")]
    for row in rows:
        for c, col in enumerate(("town R@1", "town AuROC")):
            finite = [v[c] for v in values[row["method"]] if not math.isnan(v[c])]
            assert float(row[col]) == pytest.approx(np.mean(finite), abs=1e-4)
            assert float(row[f"{col}_std"]) == pytest.approx(np.std(finite, ddof=1), abs=1e-4)
    md = (tmp_path / "out" / "table1_native.md").read_text()
    assert "82.2 ± 2.3" in md and "mean ± std over 3 seeds" in md
    assert "seeds (0, 1, 2)" in (tmp_path / "out" / "summary.md").read_text()


def test_mean_std_of_too_few_values() -> None:
    assert mean_std([1.0]) == (1.0, pytest.approx(math.nan, nan_ok=True))
    assert all(math.isnan(v) for v in mean_std([math.nan, math.nan]))


def test_runs_of_other_benchmarks_or_the_same_seed_are_refused(tmp_path) -> None:
    a = _run(tmp_path / "a", 0, {"standard": (80.0, 70.0)})
    b = _run(tmp_path / "b", 1, {"standard": (81.0, 71.0)}, name="other")
    with pytest.raises(UalprError, match="differs in name, not only in seed"):
        combine_runs([a, b], tmp_path / "out")
    c = _run(tmp_path / "c", 0, {"standard": (81.0, 71.0)})
    with pytest.raises(UalprError, match="share seeds"):
        combine_runs([a, c], tmp_path / "out")
    d = _run(tmp_path / "d", 2, {"ensemble": (81.0, 71.0)})
    with pytest.raises(UalprError, match="rows differ"):
        combine_runs([a, d], tmp_path / "out")
    with pytest.raises(UalprError, match="at least two"):
        combine_runs([a], tmp_path / "out")
    with pytest.raises(UalprError, match="not a benchmark output folder"):
        combine_runs([a, tmp_path], tmp_path / "out")
    e = _run(tmp_path / "e", 3, {"standard": (81.0, 71.0)}, table="other.csv")
    with pytest.raises(UalprError, match="no tables in common"):
        combine_runs([a, e], tmp_path / "out")


def test_cli_combines_and_reports_errors_on_one_line(tmp_path, capsys) -> None:
    a = _run(tmp_path / "a", 0, {"standard": (80.0, 70.0)})
    b = _run(tmp_path / "b", 1, {"standard": (82.0, 72.0)})
    assert main(["combine", str(a), str(b), "--out", str(tmp_path / "out")]) == 0
    assert float(_rows(tmp_path / "out" / "table1_native.csv")[0]["town R@1"]) == 81.0
    assert main(["combine", str(a), str(a), "--out", str(tmp_path / "out")]) == 2
    assert "share seeds" in capsys.readouterr().err


def test_benchmark_refuses_a_folder_of_another_seed(tmp_path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "benchmark_config.yaml").write_text(yaml.safe_dump({"name": "smoke", "seed": 0}))
    with pytest.raises(ConfigError, match="holds the run of seed 0, not 1"):
        run_benchmark(REPO / "configs" / "benchmark" / "smoke.yaml", out, seed=1)


def _benchmark_run(folder: Path, seed: int, auroc_shift: float) -> Path:
    """A benchmark output folder as the runner writes it, for two methods on a cross-run and an
    in-session set whose per-query tables differ by seed (noise) and method (`auroc_shift`)."""
    from ualpr.benchmark.cells import load_cells
    from ualpr.benchmark.results import results_document, write_results
    from ualpr.evaluation.bootstrap import BootstrapOptions
    from ualpr.evaluation.protocols import summarize
    from ualpr.evaluation.table import QueryTable, error_types
    from ualpr.report.tables import main_table, to_csv

    rng = np.random.default_rng(seed)
    n = 240
    layout = {"town": ("cross_run", np.ones(n, bool)),
              "loop": ("insession", np.arange(n) % 3 != 0)}
    for name, (protocol, has) in layout.items():
        base = rng.normal(size=n)
        for method, shift in (("standard", 0.0), ("ensemble", auroc_shift)):
            u = base + rng.normal(0, 0.3, n)
            correct = has & (rng.random(n) < 1 / (1 + np.exp(2 * (u - shift * (u > 0)))))
            t = QueryTable(
                set_name=np.full(n, name), protocol=np.full(n, protocol),
                db_run=np.zeros(n, int), query_run=np.full(n, 1 if protocol == "cross_run" else -1),
                query_index=np.arange(n), query_path=np.full(n, "q"), num_database=np.full(n, 99),
                top1_index=np.zeros(n, int), top1_path=np.full(n, "d"),
                top1_distance_m=np.zeros(n), correct=correct, has_true_match=has,
                first_correct_rank=np.where(correct, 0, -1), uncertainty=u,
                uncertainty_similarity=np.tanh(u), error_type=error_types(correct, has),
                query_time_s=np.arange(n) * 2.0,
                # the ensemble's U is a function of its descriptors' norm: flagged every seed
                query_descriptor_l1=(u + 5 if method == "ensemble" else rng.uniform(1, 2, n)))
            d = folder / "results" / "town" / method / name
            d.mkdir(parents=True)
            t.to_csv(d / "queries.csv")
            metrics = {k: (None if isinstance(v, float) and math.isnan(v) else v)
                       for k, v in summarize(t).items()}
            (d / "metrics.json").write_text(json.dumps(metrics))
    options = BootstrapOptions(resamples=300)
    cells, checks = load_cells(folder, {"town": ["standard", "ensemble"]}, ["town", "loop"],
                               lambda train, ts: ts != "town", options, "standard")
    doc = results_document(cells, ["town", "loop"], code="x", name="demo", seed=seed,
                           bootstrap=options, baseline="standard", reference="ensemble",
                           checks=checks,
                           sets={"town": {"protocol": "cross-run"},
                                 "loop": {"protocol": "in-session"}})
    write_results(folder / "results.json", doc)
    (folder / "tables").mkdir()
    (folder / "tables" / "table1_native.csv").write_text(to_csv(main_table(
        cells, ["town", "loop"], "standard")))
    (folder / "benchmark_config.yaml").write_text(yaml.safe_dump({"name": "demo", "seed": seed}))
    return folder


def test_interval_tables_pool_seeds_then_queries(tmp_path) -> None:
    runs = [_benchmark_run(tmp_path / f"s{s}", s, 1.5) for s in range(3)]
    combine_runs(runs, tmp_path / "out")
    rows = {r["method"]: r for r in _rows(tmp_path / "out" / "table1_native.csv")}
    single = [{r["method"]: r for r in _rows(run / "tables" / "table1_native.csv")}
              for run in runs]
    col = "town AuROC"
    values = [float(s["ensemble"][col]) for s in single]
    assert float(rows["ensemble"][col]) == pytest.approx(np.mean(values), abs=1e-3)
    assert float(rows["ensemble"][f"{col}_std"]) == pytest.approx(np.std(values, ddof=1),
                                                                   abs=1e-3)
    lo, hi = float(rows["ensemble"][f"{col}_lo"]), float(rows["ensemble"][f"{col}_hi"])
    assert lo < float(rows["ensemble"][col]) < hi
    # the pooled interval covers the seeds' spread of values
    assert lo < min(values) and max(values) < hi
    assert "_diff_lo" in "".join(rows["ensemble"])  # paired with Standard over seeds too
    md = (tmp_path / "out" / "table1_native.md").read_text()
    assert "(3 seeds)" in md and "resamples seeds, then queries" in md and " ±" in md
    assert (tmp_path / "out" / "table2_error_types.csv").is_file()
    assert (tmp_path / "out" / "differences.csv").is_file()
    degeneracy = {r["method"]: r for r in _rows(tmp_path / "out" / "degeneracy.csv")}
    assert degeneracy["ensemble"]["town"].endswith("✗ 3/3")
    assert "✗" not in degeneracy["standard"]["town"]


def test_judgement_and_view_tables_are_not_averaged(tmp_path) -> None:
    """Calibration's cells are judgements ("17.1 [12.9, 28.6] calibrated") and differ between
    seeds, the summary and tidy tables are views of Table I: none is averaged or refused."""
    runs = []
    for s, verdict in enumerate(("17.1 [12.9, 28.6] calibrated", "43.9 [19.6, 34.9] ✗")):
        run = _run(tmp_path / f"s{s}", s, {"standard": (80.0 + s, 70.0)})
        (run / "tables" / "calibration.csv").write_text(
            f'trained on,method,town\ntown,standard+learned,"{verdict}"\n')
        (run / "tables" / "summary.csv").write_text(
            "method,R@1" + (",R@1_lo" if s else "") + "\nstandard,80.0" + (",70.0" if s else "")
            + "\n")
        runs.append(run)
    written = combine_runs(runs, tmp_path / "out")
    assert [p.name for p in written] == ["table1_native.csv"]
    assert not (tmp_path / "out" / "calibration.csv").exists()

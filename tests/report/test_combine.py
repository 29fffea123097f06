"""`ualpr combine`: benchmark tables as mean ± std over seeds, and what it refuses."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from ualpr.benchmark.runner import run_benchmark
from ualpr.cli import main
from ualpr.errors import ConfigError, UalprError
from ualpr.report.combine import combine_runs, mean_std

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
            assert float(row[f"{col} std"]) == pytest.approx(np.std(finite, ddof=1), abs=1e-4)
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

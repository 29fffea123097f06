"""Benchmark tables over runs that differ only in their seed: means, spreads and intervals.

One seed decides little: on the demo, Standard's mean AuROC moved by two points between two
runs whose only difference was the rounding of one product. `ualpr benchmark --seed S` runs one
seed into its own folder; `combine_runs` checks that the folders come from the same benchmark
(saved configs equal but for `seed`, distinct seeds, the same rows and columns) and writes

* Tables I, I bis, II, the differences and the cost-benefit table rebuilt from every run's
  per-query tables: each cell is the mean over seeds, `±` the standard deviation over seeds, and
  `[lo, hi]` a 95% interval that includes the variation between seeds: a two-stage bootstrap
  that resamples seeds, then queries (`ualpr.evaluation.bootstrap.pool_seeds`), paired across
  methods, so ▲ / ▼ compare with Standard over seeds and queries alike;
* every other table (run time, ensemble sizes, architectures) as the mean and the sample
  standard deviation of every cell over the runs.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ualpr.benchmark.cells import load_cells
from ualpr.configfile import read_yaml
from ualpr.errors import UalprError
from ualpr.evaluation.bootstrap import BootstrapOptions, pool_seeds
from ualpr.fileio import read_csv_rows, write_text_atomic
from ualpr.report.latex import to_latex
from ualpr.report.tables import (
    CellResult,
    Table,
    cost_benefit_table,
    difference_table,
    error_type_table,
    main_table,
    to_csv,
    to_markdown,
)

CONFIG_NAME = "benchmark_config.yaml"


@dataclass
class CsvTable:
    """A table as written by the benchmark: label columns first, then numeric columns."""

    header: list[str]
    rows: list[list[str]]

    @property
    def labels(self) -> int:
        """How many leading columns are labels (a column with any non-number is one)."""
        n = 0
        for c in range(len(self.header)):
            if all(_number(row[c]) is not None for row in self.rows):
                break
            n += 1
        return n

    def keys(self, labels: int) -> list[tuple[str, ...]]:
        return [tuple(row[:labels]) for row in self.rows]


def _number(text: str) -> float | None:
    try:
        return float(text)
    except ValueError:
        return None


def read_csv_table(path: Path) -> CsvTable:
    rows = read_csv_rows(path, "table")  # refused before reading if not a UTF-8 CSV file
    if not rows:
        raise UalprError(f"{path}: empty table")
    if any(len(r) != len(rows[0]) for r in rows):
        raise UalprError(f"{path}: rows of different lengths")
    return CsvTable(rows[0], rows[1:])


# Tables that are views of others (the report's summary of Table I's averages, the tidy
# long form): combine averages the tables they come from instead.
NOT_COMBINED = ("summary", "tidy")


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation of the finite values (nan where there are too few)."""
    finite = [v for v in values if math.isfinite(v)]
    if not finite:
        return math.nan, math.nan
    mean = sum(finite) / len(finite)
    if len(finite) < 2:
        return mean, math.nan
    return mean, math.sqrt(sum((v - mean) ** 2 for v in finite) / (len(finite) - 1))


def combine_tables(name: str, tables: Sequence[CsvTable], runs: Sequence[Path]) -> CsvTable:
    """Cell-wise mean and std; labels and column names must agree across runs."""
    first = tables[0]
    labels = first.labels
    for run, t in zip(runs[1:], tables[1:], strict=True):
        if t.header != first.header:
            raise UalprError(f"{run / 'tables' / name}: columns differ from {runs[0]}'s")
        if t.keys(labels) != first.keys(labels):
            raise UalprError(f"{run / 'tables' / name}: rows differ from {runs[0]}'s")
    header = first.header[:labels]
    for col in first.header[labels:]:
        header += [col, f"{col}_std"]
    rows = []
    for r, row in enumerate(first.rows):
        out = list(row[:labels])
        for c in range(labels, len(first.header)):
            cells = [_number(t.rows[r][c]) for t in tables]
            values = [math.nan if v is None else v for v in cells]
            out += [f"{v:.4f}" for v in mean_std(values)]
        rows.append(out)
    return CsvTable(header, rows)


def _markdown(name: str, table: CsvTable, labels: int, n: int) -> str:
    """`mean ± std` per cell, one decimal."""
    header = table.header[:labels] + table.header[labels::2]
    rows = []
    for row in table.rows:
        cells: list[object] = list(row[:labels])
        for c in range(labels, len(row), 2):
            mean, std = float(row[c]), float(row[c + 1])
            cells.append("–" if math.isnan(mean) else
                         f"{mean:.1f}" + ("" if math.isnan(std) else f" ± {std:.1f}"))
        rows.append(cells)
    return to_markdown(Table(f"{name}: mean ± std over {n} seeds", header, rows))


def _seed_and_config(run: Path) -> tuple[int, dict]:
    path = run / CONFIG_NAME
    if not path.is_file():
        raise UalprError(f"{run}: not a benchmark output folder (no {CONFIG_NAME})")
    config = read_yaml(path, "saved benchmark config") or {}
    if not isinstance(config, dict):
        raise UalprError(f"{path}: not a benchmark config (a mapping)")
    seed = config.pop("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise UalprError(f"{path}: seed {seed!r} is not an integer")
    return seed, config


def pooled_cells(runs: Sequence[Path], docs: Sequence[dict],
                 ) -> tuple[list[CellResult], list[str], BootstrapOptions]:
    """Every cell pooled over the runs: the mean over seeds, the per-seed values, and
    replicates that resample seeds, then queries (the same query resample for every seed)."""
    first = docs[0]
    layout = {train: list(by_method) for train, by_method in first["cells"].items()}
    sets = list(next(iter(next(iter(first["cells"].values())).values())))
    for run, doc in zip(runs[1:], docs[1:], strict=True):
        other = {train: list(by_method) for train, by_method in doc["cells"].items()}
        other_sets = list(next(iter(next(iter(doc["cells"].values())).values())))
        if other != layout or other_sets != sets:
            raise UalprError(f"{run}: its results hold other methods or test sets than "
                             f"{runs[0]}'s")
    options = BootstrapOptions(**first["bootstrap"])

    def novel(train: str, test_set: str) -> bool:
        return bool(first["cells"][train][layout[train][0]][test_set]["novel"])

    per_set = {name: dataclasses.replace(options, block_s=entry["bootstrap_block_s"])
               for name, entry in first.get("sets", {}).items()
               if isinstance(entry, dict) and entry.get("bootstrap_block_s")}
    per_run = [load_cells(run, layout, sets, novel, options, first["baseline"], per_set)[0]
               for run in runs]
    pooled = []
    for group in zip(*per_run, strict=True):
        c0 = group[0]
        sizes = {g.metrics.get("num_queries") for g in group}
        if len(sizes) > 1:
            raise UalprError(f"{c0.test_set}: the runs evaluated different queries "
                             f"({', '.join(map(str, sorted(sizes)))} rows)")
        values = {k: np.array([float(g.metrics.get(k, math.nan)) for g in group])
                  for k in c0.metrics}
        with np.errstate(all="ignore"):
            metrics = {k: float(np.nanmean(v)) if np.isfinite(v).any() else math.nan
                       for k, v in values.items()}
        reps = {k: pool_seeds([g.replicates[k] for g in group], options.seed)
                for k in c0.replicates if all(k in g.replicates for g in group)}
        pooled.append(CellResult(c0.train_env, c0.method, c0.test_set, c0.novel, metrics, reps,
                                 values))
    return pooled, sets, options


def _runtime_means(runs: Sequence[Path]) -> list[dict]:
    """Table III's rows with ms per query averaged over the runs (for the cost-benefit table)."""
    rows: dict[str, dict] = {}
    for run in runs:
        path = run / "runtime.json"
        if not path.is_file():
            return []
        for row in json.loads(path.read_text()):
            key = row.get("name", row["method"])
            first = {k: v for k, v in row.items()  # one run's quartiles are no mean's
                     if k not in ("ms_per_query_p25", "ms_per_query_p75")}
            rows.setdefault(key, {**first, "ms": []})["ms"].append(float(row["ms_per_query"]))
    return [{**r, "ms_per_query": sum(r["ms"]) / len(r["ms"])} for r in rows.values()]


def degeneracy_over_seeds(docs: Sequence[dict]) -> Table:
    """The degeneracy check per method and test set over the runs: the range of the rank
    correlation with the descriptor norm, and in how many seeds the uncertainty was flagged."""
    first = docs[0]["cells"]
    sets = list(next(iter(next(iter(first.values())).values())))
    rows: list[list[object]] = []
    for train, by_method in first.items():
        for method in by_method:
            checks = [[(d["cells"][train][method][ts].get("degeneracy") or {}) for d in docs]
                      for ts in sets]
            if not any(c.get("checked") for per_set in checks for c in per_set):
                continue
            row: list[object] = [train, method]
            for per_set in checks:
                rhos = [c["spearman_l1"] for c in per_set if c.get("spearman_l1") is not None]
                flagged = sum(bool(c.get("degenerate")) for c in per_set)
                text = (f"ρ {min(rhos):+.2f}..{max(rhos):+.2f}" if rhos else "–")
                row.append(text + (f" ✗ {flagged}/{len(docs)}" if flagged else ""))
            rows.append(row)
    return Table(f"Degeneracy check of the native uncertainties ({len(docs)} seeds)",
                 ["trained on", "method", *sets], rows,
                 note="ρ: the range over seeds of the Spearman correlation of the native "
                      "uncertainty with the descriptor's L1 norm; ✗ k/S: degenerate (nearly "
                      "constant or |ρ| > 0.9) in k of the S seeds.")


def interval_tables(runs: Sequence[Path]) -> dict[str, Table]:
    """Tables I, I bis, II, the differences and the cost-benefit table over the runs' seeds;
    {} when a run has no results.json (written before intervals existed)."""
    if not all((r / "results.json").is_file() for r in runs):
        return {}
    from ualpr.benchmark.results import read_results

    docs = [read_results(r / "results.json") for r in runs]
    cells, sets, options = pooled_cells(runs, docs)
    base, ref = docs[0]["baseline"], docs[0].get("reference")
    n = len(runs)
    note = (f" Pooled over {n} seeds: mean ± std over seeds, [lo, hi] a 95% interval that "
            "resamples seeds, then queries.")
    tables = {
        "table1_native": main_table(cells, sets, base, level=options.level),
        "table1_similarity": main_table(
            cells, sets, base, suffix="_similarity", level=options.level,
            title="Table I bis: similarity-based uncertainty, as the released code scores "
                  "every method"),
        "differences": difference_table(cells, sets, base, level=options.level),
    }
    insession = [ts for ts in sets if docs[0]["sets"].get(ts, {}).get("protocol")
                 == "in-session"]
    if insession:
        tables["table2_error_types"] = error_type_table(cells, insession, base,
                                                        level=options.level)
    runtime = _runtime_means(runs)
    if runtime:
        tables["cost_benefit"] = cost_benefit_table(cells, runtime, base, ref,
                                                    level=options.level)
    for table in tables.values():
        table.title += f" ({n} seeds)"
        table.note += note
    tables["degeneracy"] = degeneracy_over_seeds(docs)
    return tables


def combine_runs(runs: Sequence[str | Path], out: str | Path) -> list[Path]:
    """Write `out/<table>.{csv,md,tex}` for every table all `runs` have (Tables I, I bis, II,
    the differences and the cost-benefit table with pooled intervals; the others as mean and
    std columns), plus `out/summary.md` and `out/combined.json`; returns the CSV paths."""
    runs = [Path(r) for r in runs]
    if len(runs) < 2:
        raise UalprError("combine needs at least two benchmark output folders")
    seeds, configs = zip(*(_seed_and_config(r) for r in runs), strict=True)
    for run, config in zip(runs[1:], configs[1:], strict=True):
        if config != configs[0]:
            keys = sorted(k for k in set(config) | set(configs[0])
                          if config.get(k) != configs[0].get(k))
            raise UalprError(f"{run}: another benchmark than {runs[0]} (its config differs in "
                             f"{', '.join(keys)}, not only in seed)")
    if len(set(seeds)) < len(seeds):
        raise UalprError(f"the runs share seeds ({', '.join(map(str, seeds))}); combine runs "
                         "of different seeds (`ualpr benchmark --seed S`)")
    names = sorted(set.intersection(*({p.name for p in (r / "tables").glob("*.csv")}
                                      for r in runs)))
    if not names:
        raise UalprError(f"{runs[0]}: no tables in common with the other runs (run the "
                         "benchmark to the end first)")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written, sections = [], [f"# {configs[0].get('name', 'benchmark')}: {len(runs)} seeds "
                             f"({', '.join(map(str, seeds))})", ""]
    pooled = interval_tables(runs)
    for stem, table in pooled.items():
        path = out / f"{stem}.csv"
        write_text_atomic(path, to_csv(table))
        write_text_atomic(path.with_suffix(".tex"), to_latex(table, label=stem))
        md = to_markdown(table)
        write_text_atomic(path.with_suffix(".md"), md)
        sections.append(md)
        written.append(path)
    for name in names:
        if Path(name).stem in pooled:
            continue
        tables = [read_csv_table(r / "tables" / name) for r in runs]
        labels = tables[0].labels
        if labels == len(tables[0].header) or Path(name).stem in NOT_COMBINED:
            continue  # judgements (calibration's text), or a view of other tables
        combined = combine_tables(name, tables, runs)
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerows([combined.header, *combined.rows])
        path = out / name
        write_text_atomic(path, buf.getvalue())
        md = _markdown(Path(name).stem, combined, labels, len(runs))
        write_text_atomic(path.with_suffix(".md"), md)
        sections.append(md)
        written.append(path)
    write_text_atomic(out / "summary.md", "\n".join(sections))
    write_text_atomic(out / "combined.json", json.dumps(
        {"runs": [str(r) for r in runs], "seeds": list(seeds),
         "tables": [p.name for p in written]}, indent=2) + "\n")
    return written

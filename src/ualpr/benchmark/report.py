"""From the benchmark's results folders to `report.md`, `report.html`, tables and figures.

Everything here is recomputed from files on disk (`results/<train>/<method>/<set>/metrics.json`
and `queries.csv`), so a report can be rebuilt without re-running any network.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np

from ualpr import plotstyle
from ualpr.benchmark.cells import load_cells, read_metrics, read_query_table, set_summaries
from ualpr.benchmark.config import BenchmarkConfig
from ualpr.benchmark.results import results_document, write_results
from ualpr.benchmark.steps import StepStore
from ualpr.data.sets import CrossRunSet, InSessionSet
from ualpr.evaluation.metrics import error_rejection_curve
from ualpr.evaluation.reliability import reliability_diagrams
from ualpr.evaluation.table import QueryTable
from ualpr.fileio import write_text_atomic
from ualpr.methods import VERIFIED, display_name, method_class, method_names
from ualpr.provenance import code_hash, environment_info, machine_name
from ualpr.report import figures
from ualpr.report.document import Report, Section, write_report
from ualpr.report.tables import (
    TABLE1_METRICS,
    CellIndex,
    CellResult,
    Estimate,
    Table,
    calibration_table,
    cost_benefit_table,
    degeneracy_table,
    difference_table,
    direction_table,
    error_type_table,
    loop_closure_table,
    main_table,
    runtime_table,
    summary_table,
)
from ualpr.report.tidy import tidy_csv

if TYPE_CHECKING:
    import torch


class BenchmarkRunner(Protocol):
    """What the report reads of a benchmark run (`ualpr.benchmark.runner.BenchmarkRunner`)."""

    out: Path
    cfg: BenchmarkConfig
    steps: StepStore
    started: float
    baseline: str
    reference: str | None
    device: torch.device  # where evaluation and the run-time table ran

    @property
    def data_dir(self) -> Path: ...

    def environment_of(self, set_name: str) -> str: ...

RECALL_KS = range(1, 26)
def _cells(runner: BenchmarkRunner, results: dict, sets: list,
           ) -> tuple[list[CellResult], dict[tuple[str, str, str], dict]]:
    """Every (training set, method, test set) cell with its paired bootstrap replicates, and
    the degeneracy checks."""
    def novel(train_set: str, test_set: str) -> bool:
        return runner.environment_of(test_set) != runner.environment_of(train_set)

    methods = {train: list(by_method) for train, by_method in results.items()}
    return load_cells(runner.out, methods, [s.name for s in sets], novel,
                      runner.cfg.intervals.options(), runner.baseline,
                      {s.name: runner.cfg.bootstrap(s.name) for s in sets})


def _set_summaries(runner: BenchmarkRunner, results: dict, sets: list) -> dict[str, dict]:
    train_set = next(iter(results))
    base = runner.baseline
    method = base if base in results[train_set] else next(iter(results[train_set]))
    summaries = set_summaries(runner.out, train_set, method, [s.name for s in sets])
    for s in sets:
        metrics = read_metrics(runner.out, train_set, method, s.name)
        summaries[s.name].update(
            place_radius_m=runner.cfg.protocol(s.name).place_radius(s),
            bootstrap_units=metrics.get("bootstrap_units"),
            bootstrap_block_s=metrics.get("bootstrap_block_s"))
    return summaries


def _step_seconds(runner: BenchmarkRunner) -> dict[str, float]:
    """Seconds spent per kind of step (generate, train, eval, runtime), as last run."""
    out: dict[str, float] = {}
    for record in runner.steps.all_records():
        kind = record.name.split("/", 1)[0]
        out[kind] = round(out.get(kind, 0.0) + record.seconds, 1)
    return out


def _verdicts(cells: list[CellResult], names: list[str], level: float, baseline: str,
              reference: str | None) -> list[str]:
    """Sentences for the report's introduction: does the benchmark separate the reference
    ensemble from the baseline on the average AuROC, R@1 and AuER?"""
    index = CellIndex(cells)
    if baseline not in index.methods or reference not in index.methods:
        return []
    lines = []
    for env in index.train_envs:
        parts = []
        for key, label, direction in TABLE1_METRICS:
            value = (index.average(env, reference, names, key)
                     - index.average(env, baseline, names, key))
            diff = index.average_cell(env, reference, names, key, direction, baseline, level)
            if not math.isfinite(diff.diff_lo):
                parts.append(f"{label} {value:+.1f} (no interval)")
                continue
            verdict = {1: "better", -1: "worse", 0: "not separated"}[diff.verdict]
            parts.append(f"{label} {value:+.1f} [{diff.diff_lo:+.1f}, {diff.diff_hi:+.1f}]: "
                         f"{verdict}")
        lines.append(f"Trained on {env}, {display_name(reference)} minus "
                     f"{display_name(baseline)} on the mean over the test sets (95% "
                     "paired-bootstrap interval of the difference): " + "; ".join(parts) + ".")
    return lines


def _table(runner: BenchmarkRunner, train_set: str, method: str, test_set: str) -> QueryTable:
    return read_query_table(runner.out, train_set, method, test_set)


def _figures(runner: BenchmarkRunner, sets: list, results: dict,
             ablation: dict) -> dict[str, list[tuple[str, Path]]]:
    """The figures by the report section they belong to: curves, calibration, ablation,
    route."""
    fig_dir = runner.out / "figures"
    by_kind: dict[str, list[tuple[str, Path]]] = {
        "curves": [], "calibration": [], "ablation": [], "route": []}
    out = by_kind["curves"]
    names = [s.name for s in sets]
    for train_set, by_method in results.items():
        recall = {ts: {m: [by_method[m][ts].get(f"recall@{k}", math.nan) for k in RECALL_KS]
                       for m in by_method} for ts in names}
        draw = functools.partial(figures.recall_curves,
                                 title=f"Recall@K (trained on {train_set})")
        out += _curve_figures(runner, fig_dir / f"recall_{train_set}", "Recall@K", draw, recall,
                              _scores(by_method, names, "recall@1", +1), train_set)
        pr, er = {}, {}
        for ts in names:
            pr[ts], er[ts] = {}, {}
            for m in by_method:
                t = _table(runner, train_set, m, ts)
                pr[ts][m] = (t.correct, t.uncertainty)
                curve = error_rejection_curve(t.correct, t.uncertainty,
                                              rejection=np.linspace(0, 1, 101))
                er[ts][m] = (curve.rejection, 100 * curve.error_rate)
        out += _curve_figures(runner, fig_dir / f"pr_{train_set}",
                              "Precision-recall of accepted predictions",
                              figures.precision_recall_curves, pr,
                              _scores(by_method, names, "auroc", +1), train_set)
        out += _curve_figures(runner, fig_dir / f"er_{train_set}",
                              "Error vs rejection (native uncertainty)",
                              figures.error_rejection_curves, er,
                              _scores(by_method, names, "auer", -1), train_set)
        probabilistic = [m for m in by_method if not m.endswith(VERIFIED)
                         and method_class(m).uncertainty_is_error_probability]
        if probabilistic:
            reliability = {ts: {m: (pr[ts][m][0], 1.0 - pr[ts][m][1]) for m in probabilistic}
                           for ts in names}
            by_kind["calibration"].append((
                f"Reliability of P(correct) = 1 - U, trained on {train_set}",
                reliability_diagrams(reliability, fig_dir / f"reliability_{train_set}.png",
                                     title=f"Reliability of P(correct) (trained on {train_set})",
                                     name=display_name)))
        if train_set in ablation and ablation[train_set]:
            sizes = sorted(ablation[train_set])
            base = by_method[runner.baseline]
            gains = {
                label: {ts: [ablation[train_set][m][ts][key] - base[ts][key] for m in sizes]
                        for ts in names}
                for key, label in (("recall@1", "R@1"), ("auroc", "AuROC"))
            }
            path = fig_dir / f"ablation_{train_set}.png"
            by_kind["ablation"].append((
                f"{display_name(str(runner.reference))} size ablation (gain over "
                f"{display_name(runner.baseline)}), trained on {train_set}",
                figures.ensemble_size_ablation(gains, sizes, path)))
        insession = [s for s in sets if isinstance(s, InSessionSet)]
        if insession:
            s = insession[0]
            method = runner.reference if runner.reference in by_method else runner.baseline
            t = _table(runner, train_set, method, s.name)
            index = {p: i for i, p in enumerate(s.paths())}
            is_query = np.zeros(len(s.scans), bool)
            rows = np.array([index[p] for p in t.query_path])
            is_query[rows] = True
            order = np.argsort(rows)  # precision_map wants queries in scan order
            path = fig_dir / f"map_{train_set}_{s.name}.png"
            by_kind["route"].append((
                f"{s.name}: {display_name(method)} trained on {train_set}, the queries a "
                "threshold on its uncertainty accepts at 95% and at 99% precision",
                figures.precision_map(s.positions, t.correct[order], t.uncertainty[order],
                                      is_query, t.has_true_match[order], path,
                                      title=f"{s.name} ({display_name(method)})")))
    return by_kind


def _scores(by_method: dict, sets: Sequence[str], key: str, sign: int) -> dict[str, float]:
    """Each method's mean `key` over `sets`, times `sign` (-1 where lower is better): higher
    ranks first; -inf without a finite value (ranked last)."""
    out = {}
    for method, by_set in by_method.items():
        values = [by_set[ts].get(key) for ts in sets]
        finite = [float(v) for v in values if v is not None and math.isfinite(v)]
        out[method] = sign * sum(finite) / len(finite) if finite else -math.inf
    return out


def _curve_figures(runner: BenchmarkRunner, stem: Path, caption: str,
                   draw: Callable[[dict, Path], Path], data: dict, score: Mapping[str, float],
                   train: str) -> list[tuple[str, Path]]:
    """One figure per group of `curve_groups` (`stem.png`, `stem_2.png`, ...)."""
    methods = list(next(iter(data.values()), {}))
    groups = curve_groups(methods, score, runner.baseline)
    out = []
    for i, group in enumerate(groups):
        what = ("the paper's methods and the best beyond them" if i == 0 else
                f"the other methods, {i + 1} of {len(groups)}")
        path = stem.with_name(stem.name + ("" if i == 0 else f"_{i + 1}") + ".png")
        out.append((f"{caption}, trained on {train}: {what}",
                    draw({ts: {m: data[ts][m] for m in group} for ts in data}, path)))
    return out


def curve_groups(methods: Sequence[str], score: Mapping[str, float],
                 baseline: str) -> list[list[str]]:
    """The methods of a figure of curves, at most `plotstyle.MAX_CURVES` to a panel: the paper's
    (`Method.paper`) and the best other by `score`; then the rest, in the config's order, in
    figures of their own, each with `baseline` to compare against."""
    def in_paper(m: str) -> bool:
        return not m.endswith(VERIFIED) and m in method_names() and method_class(m).paper

    room = plotstyle.MAX_CURVES
    paper = [m for m in methods if in_paper(m)][:room - 1]
    others = [m for m in methods if m not in paper]
    best = max(others, key=lambda m: score.get(m, -math.inf), default=None)
    first = [m for m in methods if m in paper or m == best]
    rest = [m for m in others if m != best]
    step = room - (1 if baseline in methods else 0)
    groups = [first] + [([baseline] if baseline in methods else []) + rest[i:i + step]
                        for i in range(0, len(rest), step)]
    return [g for g in groups if g]


def _pareto(runner: BenchmarkRunner, cells: list[CellResult], runtime: list[dict]) -> list:
    """AuROC and AuER (averaged over the test sets) against ms per query, per method, with the
    Pareto front (higher AuROC, lower AuER)."""
    ms = {row.get("name", row["method"]): float(row["ms_per_query"]) for row in runtime}
    out = []
    for train_set in dict.fromkeys(c.train_env for c in cells):
        for key, label in (("auroc", "AuROC"), ("auer", "AuER")):
            points = {}
            for method, cost in ms.items():
                vals = [c.metrics.get(key, math.nan) for c in cells
                        if c.train_env == train_set and c.method == method]
                vals = [v for v in vals if not math.isnan(v)]
                if vals:
                    points[method] = (cost, sum(vals) / len(vals))
            path = runner.out / "figures" / f"pareto_{key}_{train_set}.png"
            out.append((f"{label} (mean over test sets) vs cost per query, trained on {train_set}",
                        figures.pareto(points, path, metric=f"mean {label} (%)",
                                       title=f"{label} vs cost (trained on {train_set})",
                                       higher_is_better=key == "auroc")))
    return out


def _architectures(runner: BenchmarkRunner, results: dict, architectures: dict,
                   names: list[str]) -> tuple[list, list]:
    """Figure 4 and its table: the reference ensemble minus the baseline per network, test set
    and metric."""
    from ualpr.report.tables import Label
    from ualpr.training import load_config

    main = load_config(runner.cfg.path(runner.cfg.network)).model.name
    figs, rows = [], []
    base, ref = runner.baseline, str(runner.reference)
    shown = {m: display_name(m) for m in (base, ref)}
    for train_set, by_network in architectures.items():
        networks = {main: results.get(train_set, {}), **by_network}
        gains: dict[str, dict[str, dict[str, float]]] = {"R@1": {}, "AuROC": {}}
        for network, by_method in networks.items():
            if base not in by_method or ref not in by_method:
                continue
            def value(method: str, ts: str, key: str, by_method=by_method) -> float:
                v = by_method[method][ts][key]  # None: undefined (AuROC without errors)
                return math.nan if v is None else float(v)

            for key, label in (("recall@1", "R@1"), ("auroc", "AuROC")):
                gains[label][network] = {
                    ts: value(ref, ts, key) - value(base, ts, key) for ts in names}
            rows += [[train_set, network, ts, value(base, ts, "recall@1"),
                      value(ref, ts, "recall@1"), value(base, ts, "auroc"),
                      value(ref, ts, "auroc")] for ts in names]
        path = runner.out / "figures" / f"architectures_{train_set}.png"
        figs.append((f"{shown[ref]} minus {shown[base]} per network (the paper's Figure 4), "
                     f"trained on {train_set}",
                     figures.architecture_ablation(gains, path, title=f"{shown[ref]} minus "
                                                   f"{shown[base]}, per network")))
    table = Table(f"Architectures: {shown[base]} vs {shown[ref]} per network",
                  ["trained on", "network", "test set",
                   *(Label(f"{m} {metric}", f"{shown[m]} {metric}")
                     for metric in ("R@1", "AuROC") for m in (base, ref))], rows)
    return figs, [("architectures", table)] if rows else []


def build_report(runner: BenchmarkRunner, sets: list[CrossRunSet | InSessionSet],
                 results: dict, ablation: dict, runtime: list[dict],
                 architectures: dict | None = None) -> Path:
    """Every table and figure from the files on disk, results.json, and the report: the
    verdict first (`summary_table`, the forest plot), then headed sections."""
    cells, checks = _cells(runner, results, sets)
    level = runner.cfg.intervals.level
    names = [s.name for s in sets]
    insession = [s.name for s in sets if isinstance(s, InSessionSet)]
    base, ref = runner.baseline, runner.reference
    figs = _figures(runner, sets, results, ablation)
    differences = difference_table(cells, names, base, level=level)
    summary = Section(
        "What this run shows", "\n\n".join(_verdicts(cells, names, level, base, ref)),
        [("summary", summary_table(cells, names, base, runtime, level=level))],
        _forest(runner, differences))
    per_set = Section("Per test set", _method_text(runner), [
        ("table1_native", main_table(cells, names, base, level=level)),
        ("table1_similarity", main_table(
            cells, names, base, suffix="_similarity", level=level,
            title="Table I bis: similarity-based uncertainty, as the released code scores "
                  "every method")),
        ("differences", differences)])
    sections = [per_set, Section("Curves", "", [], figs["curves"])]
    if insession:
        loop = Section("In-session sets", "", [("table2_error_types", error_type_table(
            cells, insession, base, level=level))], figs["route"])
        directions = direction_table(cells, insession)
        if directions is not None:
            loop.tables.append(("directions", directions))
        closures = loop_closure_table(cells, insession, base, level=level)
        if closures is not None:
            loop.tables.append(("loop_closure", closures))
        sections.append(loop)
    calibration = calibration_table(cells, names)
    if calibration is not None or figs["calibration"]:
        sections.append(Section("Calibration", "", [("calibration", calibration)]
                                if calibration is not None else [], figs["calibration"]))
    if runtime:
        sections.append(Section("Cost", "", [
            ("table3_runtime", runtime_table(runtime, machine_name(str(runner.device)))),
            ("cost_benefit", cost_benefit_table(cells, runtime, base, ref, level=level))],
            _pareto(runner, cells, runtime)))
    ablations = Section("Ablations", "", [], figs["ablation"])
    if ablation:
        ablations.tables.append(("ensemble_sizes", _ensemble_sizes(ablation)))
    if architectures:
        arch_figs, arch_tables = _architectures(runner, results, architectures, names)
        ablations.figures += arch_figs
        ablations.tables += arch_tables
    if ablations.tables or ablations.figures:
        sections.append(ablations)
    flagged = [f"{display_name(m)} on {ts} ({c['reason']})" for (_, m, ts), c in checks.items()
               if c.get("degenerate")]
    sections.append(Section(
        "Checks", "Degeneracy check of the native uncertainties (constant, or a near-monotone "
        "function of the descriptor's norm): " + (
            "flagged " + "; ".join(flagged) + "." if flagged else "no method flagged."),
        [("degeneracy", degeneracy_table(checks, names))]))
    previews = _previews(runner)
    if previews:
        sections.append(Section("Data", "", [], previews))
    runtime_ms = {row.get("name", row["method"]): float(row["ms_per_query"])
                  for row in runtime}
    doc = results_document(cells, names, code=code_hash(), name=runner.cfg.name,
                           seed=runner.cfg.seed, bootstrap=runner.cfg.intervals.options(),
                           baseline=runner.baseline, reference=runner.reference, checks=checks,
                           sets=_set_summaries(runner, results, sets), runtime_ms=runtime_ms,
                           machine=machine_name(str(runner.device)),
                           step_seconds=_step_seconds(runner))
    write_results(runner.out / "results.json", doc)
    write_text_atomic(runner.out / "tables" / "tidy.csv",
                      tidy_csv(cells, names, base, runtime, level=level))
    report = Report(f"ualpr benchmark: {runner.cfg.name}",
                    f"Benchmark `{runner.cfg.name}`. {runner.cfg.description}",
                    summary, sections, _facts(runner), LINKS)
    return write_report(report, runner.out)["markdown"]


LINKS = [("results.json: every number of this report, machine-readable", "results.json"),
         ("benchmark_config.yaml: the resolved configuration", "benchmark_config.yaml"),
         ("tables/: every table as CSV, LaTeX and Markdown; tables/tidy.csv one row per "
          "number", "tables/"),
         ("benchmark.log: the console's log", "benchmark.log")]


def _method_text(runner: BenchmarkRunner) -> str:
    """How the tables were measured, for the section that holds them."""
    return (
        "Each method is trained on the training set named in the row and tested on every test "
        "set. Uncertainty metrics use each method's native uncertainty (Table I) and, for "
        "comparison, the similarity-based score the released code used for every method. "
        "AuER is the exact, tie-aware area; metrics.json also holds the released code's "
        "101-percentile variant (auer_released). Standard is the ensemble's member 0 and the "
        "PPE / STUN teacher.\n\n"
        "Every cell carries a 95% paired-bootstrap interval over queries "
        f"({runner.cfg.intervals.resamples} resamples; cross-run: query submaps with all their "
        f"database runs; in-session: blocks of {runner.cfg.intervals.block_s:g} s of scans), and "
        f"▲ / ▼ where the interval of the difference to {display_name(runner.baseline)} "
        "excludes 0.")


def _facts(runner: BenchmarkRunner) -> list[tuple[str, str]]:
    env = environment_info()
    versions = ", ".join(f"{k} {env[k]}" for k in ("ualpr", "python", "torch", "numpy")
                         if k in env)
    steps = runner.steps.all_records()
    return [("code", f"`{code_hash()}`"), ("seed", str(runner.cfg.seed)),
            ("data", f"`{runner.data_dir}`"), ("machine", str(env.get("machine", ""))),
            ("versions", versions),
            ("time", f"{sum(r.seconds for r in steps) / 60:.1f} min over {len(steps)} steps; "
                     f"this invocation {time.time() - runner.started:.0f} s")]


def _ensemble_sizes(ablation: dict) -> Table:
    rows = []
    for train_set, by_m in ablation.items():
        for m, by_set in sorted(by_m.items()):
            for ts, metrics in by_set.items():
                rows.append([train_set, f"M={m}", ts, float(metrics["recall@1"]),
                             float(metrics["auroc"]), float(metrics["auer"])])
    return Table("Ensemble size ablation",
                 ["trained on", "members", "test set", "R@1", "AuROC", "AuER"], rows)


def _previews(runner: BenchmarkRunner) -> list[tuple[str, Path]]:
    gen = runner.steps.record("generate")
    out = []
    for p in (gen.info.get("previews", [])[:2] if gen is not None else []):
        path = runner.data_dir / p  # relative to the data folder (absolute stays absolute)
        if path.exists():
            out.append((f"Generated world: {path.stem}", path))
    return out


def _forest(runner: BenchmarkRunner, differences: Table) -> list[tuple[str, Path]]:
    """Per training set, every method's difference to the baseline (mean over all and over
    the novel sets) with its paired interval: the forest plot of the summary."""
    out = []
    envs = list(dict.fromkeys(str(row[0]) for row in differences.rows))
    for env in envs:
        rows = [row for row in differences.rows if row[0] == env]
        data: dict[str, dict[str, dict[str, tuple[float, float, float]]]] = {}
        for g, group in enumerate(("all sets", "novel sets")):
            for k, (_, label, _) in enumerate(TABLE1_METRICS):
                for row in rows:
                    e = row[2 + 3 * g + k]
                    if isinstance(e, Estimate) and math.isfinite(e.value):
                        data.setdefault(label, {}).setdefault(group, {})[str(row[1])] = (
                            e.value, e.diff_lo, e.diff_hi)
        if data:
            base = display_name(runner.baseline)
            path = runner.out / "figures" / f"forest_{env}.png"
            out.append((f"Every method minus {base} (mean over the test sets, trained on {env}), "
                        "with the 95% paired-bootstrap interval of the difference",
                        figures.forest(data, path, reference=base,
                                       title=f"Difference to {base} (trained on {env})")))
    return out

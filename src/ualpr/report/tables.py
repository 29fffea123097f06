"""The paper's tables, built from per-cell metrics and rendered as Markdown, LaTeX and CSV.

A `Table` is plain data (a header, rows of cells, which cells are bold or marked), so every
renderer is a small function and the numbers are computed once.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Sequence
from dataclasses import dataclass, field


@dataclass(frozen=True)
class CellResult:
    """The metrics of one method, trained on one environment, tested on one set."""

    train_env: str
    method: str
    test_set: str
    novel: bool  # the test set comes from an environment the method was not trained on
    metrics: dict[str, float]


@dataclass
class Table:
    title: str
    header: list[str]
    rows: list[list[object]]
    bold: set[tuple[int, int]] = field(default_factory=set)
    marked: set[tuple[int, int]] = field(default_factory=set)  # novel-environment cells
    note: str = ""


# Direction of each metric: +1 higher is better, -1 lower is better.
TABLE1_METRICS = (("recall@1", "R@1", +1), ("auroc", "AuROC", +1), ("auer", "AuER", -1))


def _fmt(value: object, digits: int = 1) -> str:
    if isinstance(value, float):
        return "–" if math.isnan(value) else f"{value:.{digits}f}"
    return str(value)


def _mean(values: Sequence[float]) -> float:
    finite = [v for v in values if not math.isnan(v)]
    return sum(finite) / len(finite) if finite else float("nan")


def _bold_best(table: Table, rows: range, col: int, direction: int) -> None:
    values = [(r, table.rows[r][col]) for r in rows]
    values = [(r, v) for r, v in values if isinstance(v, float) and not math.isnan(v)]
    if not values:
        return
    best = max(v * direction for _, v in values)
    for r, v in values:
        if math.isclose(v * direction, best, rel_tol=0, abs_tol=1e-9):
            table.bold.add((r, col))


def main_table(
    cells: Sequence[CellResult], test_sets: Sequence[str], suffix: str = "",
    title: str = "Table I: place recognition and uncertainty per test set",
) -> Table:
    """Table I: for each training environment and method, R@1, AuROC, AuER per test set and
    their average. `suffix` picks the uncertainty ('' native, '_similarity' the cosine score);
    novel-environment cells are marked, the best value per column and training block is bold."""
    index = {(c.train_env, c.method, c.test_set): c for c in cells}
    train_envs = list(dict.fromkeys(c.train_env for c in cells))
    methods = list(dict.fromkeys(c.method for c in cells))
    header = ["trained on", "method"]
    for name in [*test_sets, "average"]:
        header += [f"{name} {label}" for _, label, _ in TABLE1_METRICS]
    table = Table(title, header, [])
    for env in train_envs:
        start = len(table.rows)
        for method in methods:
            row: list[object] = [env, method]
            per_metric: dict[str, list[float]] = {k: [] for k, _, _ in TABLE1_METRICS}
            for ts in test_sets:
                cell = index.get((env, method, ts))
                for key, _, _ in TABLE1_METRICS:
                    name = key if key.startswith("recall") else key + suffix
                    value = float(cell.metrics.get(name, math.nan)) if cell else math.nan
                    per_metric[key].append(value)
                    if cell is not None and cell.novel:
                        table.marked.add((len(table.rows), len(row)))
                    row.append(value)
            row += [_mean(per_metric[k]) for k, _, _ in TABLE1_METRICS]
            table.rows.append(row)
        block = range(start, len(table.rows))
        for col in range(2, len(header)):
            _bold_best(table, block, col, TABLE1_METRICS[(col - 2) % 3][2])
    table.note = ("† marks a novel environment (trained elsewhere). Bold: best per column within a "
                  "training environment. Uncertainty: "
                  + ("similarity-based (−cosine)." if suffix else "each method's native one."))
    return table


ERROR_TYPE_METRICS = (
    ("auroc_incorrect_match", "incorrect match AuROC", +1),
    ("auer_incorrect_match", "incorrect match AuER", -1),
    ("auroc_no_match", "no match AuROC", +1),
    ("auer_no_match", "no match AuER", -1),
)


def error_type_table(
    cells: Sequence[CellResult], test_sets: Sequence[str], baseline: str = "standard",
    suffix: str = "",
) -> Table:
    """Table II: AuROC and AuER by error type, averaged over `test_sets` (the in-session ones,
    where both error types occur): the baseline's values, then each method's difference."""
    index = {(c.train_env, c.method, c.test_set): c for c in cells}
    train_envs = list(dict.fromkeys(c.train_env for c in cells))
    methods = list(dict.fromkeys(c.method for c in cells))
    header = ["trained on", "method"] + [label for _, label, _ in ERROR_TYPE_METRICS]
    table = Table("Table II: uncertainty by error type, relative to " + baseline, header, [])

    def averaged(env: str, method: str) -> list[float]:
        out = []
        for key, _, _ in ERROR_TYPE_METRICS:
            vals = [float(index[(env, method, ts)].metrics.get(key + suffix, math.nan))
                    for ts in test_sets if (env, method, ts) in index]
            out.append(_mean(vals))
        return out

    for env in train_envs:
        if baseline not in methods:
            continue
        base = averaged(env, baseline)
        start = len(table.rows)
        table.rows.append([env, baseline, *base])
        for method in methods:
            if method == baseline:
                continue
            diff = [v - b for v, b in zip(averaged(env, method), base)]
            table.rows.append([env, f"Δ{method}", *diff])
        block = range(start + 1, len(table.rows))
        for col, (_, _, direction) in enumerate(ERROR_TYPE_METRICS, start=2):
            _bold_best(table, block, col, direction)
    table.note = (f"Averaged over {', '.join(test_sets)}. Δ rows: method minus {baseline} "
                  "(higher AuROC and lower AuER are better).")
    return table


def runtime_table(runtimes: Sequence[dict], machine: str) -> Table:
    """Table III: queries per second and milliseconds per query at batch 1."""
    rows = [[r["method"], float(r["queries_per_s"]), float(r["ms_per_query"])] for r in runtimes]
    return Table(f"Table III: run time per query at batch 1 on {machine}",
                 ["method", "queries/s", "ms/query"], rows,
                 note="Embedding one query and retrieving it against the database.")


def cost_benefit_table(
    cells: Sequence[CellResult], runtimes: Sequence[dict], baseline: str = "standard",
    reference: str = "ensemble",
) -> Table:
    """Uncertainty per cost: each method's native AuROC averaged over the test sets, its gain
    over `baseline`, that gain as a share of `reference`'s gain, and its cost per query as a
    multiple of the baseline's (the issue's goal for a sampling-free method: >= 80% of
    Ensembles' gain at <= 1.3x Standard's cost)."""
    ms = {r.get("name", r["method"]): float(r["ms_per_query"]) for r in runtimes}
    labels = {r.get("name", r["method"]): r["method"] for r in runtimes}
    train_envs = list(dict.fromkeys(c.train_env for c in cells))
    methods = list(dict.fromkeys(c.method for c in cells))
    header = ["trained on", "method", "mean AuROC", "gain", f"share of {reference}'s gain",
              "ms/query", f"cost vs {baseline}"]
    table = Table("Uncertainty gain per cost", header, [])

    def mean_auroc(env: str, method: str) -> float:
        return _mean([float(c.metrics.get("auroc", math.nan)) for c in cells
                      if c.train_env == env and c.method == method])

    for env in train_envs:
        base = mean_auroc(env, baseline)
        ref_gain = mean_auroc(env, reference) - base
        for method in methods:
            auroc = mean_auroc(env, method)
            gain = auroc - base
            share = 100 * gain / ref_gain if ref_gain and not math.isnan(ref_gain) else math.nan
            cost = ms.get(method, math.nan)
            ratio = cost / ms[baseline] if baseline in ms else math.nan
            table.rows.append([env, labels.get(method, method), auroc, gain, share, cost, ratio])
    table.note = (f"Mean over the test sets of each method's native AuROC; gain and share relative "
                  f"to {baseline} and {reference}; cost from Table III.")
    return table


# --------------------------------------------------------------------------- renderers
def to_markdown(table: Table) -> str:
    def cell(r: int, c: int, v: object) -> str:
        text = _fmt(v)
        if (r, c) in table.marked:
            text += "†"
        return f"**{text}**" if (r, c) in table.bold else text

    lines = [f"**{table.title}**", "", "| " + " | ".join(table.header) + " |",
             "|" + "|".join("---" if i < 2 else "---:" for i in range(len(table.header))) + "|"]
    for r, row in enumerate(table.rows):
        lines.append("| " + " | ".join(cell(r, c, v) for c, v in enumerate(row)) + " |")
    if table.note:
        lines += ["", table.note]
    return "\n".join(lines) + "\n"


def _latex_escape(text: str) -> str:
    for a, b in (("\\", r"\textbackslash{}"), ("&", r"\&"), ("%", r"\%"), ("_", r"\_"),
                 ("#", r"\#"), ("Δ", r"$\Delta$"), ("†", r"$^\dagger$"), ("@", "@")):
        text = text.replace(a, b)
    return text


def to_latex(table: Table) -> str:
    def cell(r: int, c: int, v: object) -> str:
        text = _latex_escape(_fmt(v))
        if (r, c) in table.marked:
            text += r"$^\dagger$"
        return rf"\textbf{{{text}}}" if (r, c) in table.bold else text

    cols = "ll" + "r" * (len(table.header) - 2)
    lines = [r"\begin{table}[t]", r"\centering", rf"\caption{{{_latex_escape(table.title)}}}",
             rf"\begin{{tabular}}{{{cols}}}", r"\hline",
             " & ".join(_latex_escape(h) for h in table.header) + r" \\ \hline"]
    for r, row in enumerate(table.rows):
        lines.append(" & ".join(cell(r, c, v) for c, v in enumerate(row)) + r" \\")
    lines += [r"\hline", r"\end{tabular}", r"\end{table}"]
    return "\n".join(lines) + "\n"


def to_csv(table: Table) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(table.header)
    for row in table.rows:
        writer.writerow([f"{v:.4f}" if isinstance(v, float) else v for v in row])
    return buf.getvalue()


def to_html(table: Table) -> str:
    import html

    def cell(r: int, c: int, v: object) -> str:
        text = html.escape(_fmt(v))
        if (r, c) in table.marked:
            text += "&dagger;"
        if (r, c) in table.bold:
            text = f"<b>{text}</b>"
        align = ' class="num"' if c >= 2 else ""
        return f"<td{align}>{text}</td>"

    head = "".join(f"<th>{html.escape(h)}</th>" for h in table.header)
    body = "\n".join(
        "<tr>" + "".join(cell(r, c, v) for c, v in enumerate(row)) + "</tr>"
        for r, row in enumerate(table.rows)
    )
    note = f"<p class='note'>{html.escape(table.note)}</p>" if table.note else ""
    return (f"<h3>{html.escape(table.title)}</h3>\n<table>\n<thead><tr>{head}</tr></thead>\n"
            f"<tbody>\n{body}\n</tbody></table>\n{note}\n")

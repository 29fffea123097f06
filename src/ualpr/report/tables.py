"""The paper's tables, built from per-cell metrics and rendered as Markdown, LaTeX and CSV.

A `Table` is plain data (a header, rows of cells, which cells are bold or marked), so every
renderer is a small function and the numbers are computed once.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from ualpr.evaluation.bootstrap import difference_interval, mean_over_sets, percentile_interval
from ualpr.methods import VERIFIED, display_name


@dataclass(frozen=True)
class CellResult:
    """The metrics of one method, trained on one environment, tested on one set.

    `replicates[key]` holds the metric's bootstrap replicates (`ualpr.evaluation.bootstrap`),
    paired with those of every other method on the same set; empty when none were computed.
    `seed_values[key]`: the metric of each seed, where the cell pools runs of several seeds.
    """

    train_env: str
    method: str
    test_set: str
    novel: bool  # the test set comes from an environment the method was not trained on
    metrics: dict[str, float]
    replicates: Mapping[str, np.ndarray] = field(default_factory=dict)
    seed_values: Mapping[str, np.ndarray] = field(default_factory=dict)


@dataclass(frozen=True)
class Estimate:
    """A table cell: a value, its 95% interval and, for a method compared with the baseline,
    the interval of the difference and the verdict: +1 significantly better than the baseline,
    -1 significantly worse, 0 not separated (or no comparison). `spread`: the std over seeds
    where cells are pooled over seeds."""

    value: float
    lo: float = math.nan
    hi: float = math.nan
    diff_lo: float = math.nan
    diff_hi: float = math.nan
    verdict: int = 0
    spread: float = math.nan
    signed: bool = False  # a difference: shown with its sign
    few_units: bool = False  # fewer than MIN_UNITS resampling units: no verdict at all

    @property
    def has_interval(self) -> bool:
        return math.isfinite(self.lo) and math.isfinite(self.hi)


# A bootstrap over fewer resampling units than this (a two-minute recording cut into 30-s
# blocks has 4) gives intervals, but they are too coarse to rest a verdict on: no ▲ / ▼.
MIN_UNITS = 20


def _verdict(dlo: float, dhi: float, direction: int, units: int | None) -> tuple[int, bool]:
    """The verdict of a paired difference interval, and whether it was withheld for having
    fewer than `MIN_UNITS` resampling units."""
    if units is not None and units < MIN_UNITS:
        return 0, True
    if dlo > 0 or dhi < 0:
        return (direction if dlo > 0 else -direction), False
    return 0, False


def estimate(value: float, reps: np.ndarray | None = None, base: np.ndarray | None = None,
             direction: int = +1, level: float = 0.95, spread: float = math.nan,
             units: int | None = None) -> Estimate:
    """The cell of `value` with the percentile interval of its replicates and, given the
    baseline's paired replicates `base`, of the difference; `direction` +1 when higher is
    better; `units`: how many resampling units the replicates drew from (no verdict below
    `MIN_UNITS`)."""
    if reps is None or len(reps) == 0:
        return Estimate(float(value), spread=spread)
    lo, hi = percentile_interval(reps, level)
    if base is None or len(base) == 0:
        return Estimate(float(value), lo, hi, spread=spread)
    dlo, dhi = difference_interval(reps, base, level)
    verdict, few = _verdict(dlo, dhi, direction, units)
    return Estimate(float(value), lo, hi, dlo, dhi, verdict, spread, few_units=few)


def _std(values: np.ndarray | None) -> float:
    """The sample standard deviation over seeds; NaN for fewer than two finite values."""
    if values is None:
        return math.nan
    finite = np.asarray(values, np.float64)
    finite = finite[np.isfinite(finite)]
    return float(np.std(finite, ddof=1)) if finite.size >= 2 else math.nan


class Label(str):
    """A label cell or column name: `key` (the string itself) in the CSV, which scripts and
    `ualpr.benchmark.combine` read, and `shown` wherever a person reads the table."""

    shown: str

    def __new__(cls, key: str, shown: str) -> Label:
        self = super().__new__(cls, key)
        self.shown = shown
        return self


def method_label(name: str, prefix: str = "") -> Label:
    """A method's row label: its registered name in the CSV, its display name elsewhere."""
    return Label(prefix + name, prefix + display_name(name))


def _shown(text: object) -> str:
    return text.shown if isinstance(text, Label) else str(text)


def _column(name: str, metric: str) -> Label:
    """A column `<set> <metric>`: keyed by the set's name, shown with its label."""
    return Label(f"{name} {metric}", f"{_shown(name)} {metric}")


def _value(cell: object) -> object:
    return cell.value if isinstance(cell, Estimate) else cell


@dataclass
class Table:
    """`groups` / `subheader`, where set, are a two-level header for LaTeX: (label, span) pairs
    over the columns ('' for an ungrouped run) and the short label of every column under them
    (Markdown, CSV and HTML keep the flat `header`). `footnotes` maps a cell to the marker
    shown after its value (the note says what it means)."""

    title: str
    header: list[str]
    rows: list[list[object]]
    bold: set[tuple[int, int]] = field(default_factory=set)
    marked: set[tuple[int, int]] = field(default_factory=set)  # novel-environment cells
    note: str = ""
    groups: list[tuple[str, int]] = field(default_factory=list)
    subheader: list[str] = field(default_factory=list)
    footnotes: dict[tuple[int, int], str] = field(default_factory=dict)


# Direction of each metric: +1 higher is better, -1 lower is better.
TABLE1_METRICS = (("recall@1", "R@1", +1), ("auroc", "AuROC", +1), ("auer", "AuER", -1))
VERDICT_NOTE = ("[lo, hi]: 95% paired-bootstrap interval over queries (cross-run: query "
                "submaps; in-session: blocks of scans). ▲ / ▼: better / worse than {baseline}, "
                "the 95% interval of the paired difference excluding 0.")
UNITS_NOTE = (" [n] after a set's name: the resampling units its intervals draw from; with "
              f"fewer than {MIN_UNITS} (a short recording in long blocks) an interval is too "
              "coarse to rest a verdict on, so those cells carry no ▲ / ▼.")


def _fmt(value: object, digits: int = 1) -> str:
    if isinstance(value, Estimate):
        if value.signed and not math.isnan(value.value):
            shown = f"{value.value:+.{digits}f}"
            return "+" + shown[1:] if float(shown) == 0 else shown  # no "-0.0"
        value = value.value
    if isinstance(value, (NotApplicable, Label)):
        return _shown(value)
    if isinstance(value, float):
        return "–" if math.isnan(value) else f"{value:.{digits}f}"
    return str(value)


def _mean(values: Sequence[float]) -> float:
    finite = [v for v in values if not math.isnan(v)]
    return sum(finite) / len(finite) if finite else float("nan")


# Half the last digit the tables show: a difference below it reads "+0.0", no improvement.
SHOWN_ZERO = 0.05


def _bold_best(table: Table, rows: range, col: int, direction: int,
               better_than: float | None = None) -> None:
    """Bold the best value of column `col` among `rows`; with `better_than`, only if it beats
    that value by a margin the table shows (a difference of 0.0, or a worse one, is no best:
    bolding it would call "nothing improved" the best improvement)."""
    values = [(r, _value(table.rows[r][col])) for r in rows]
    values = [(r, v) for r, v in values if isinstance(v, float) and not math.isnan(v)]
    if not values:
        return
    best = max(v * direction for _, v in values)
    if better_than is not None and best - better_than * direction < SHOWN_ZERO:
        return
    for r, v in values:
        if math.isclose(v * direction, best, rel_tol=0, abs_tol=1e-9):
            table.bold.add((r, col))


class CellIndex:
    """The cells by (training environment, method, test set), and their averages over sets,
    as `Estimate`s compared with a baseline (the tables and results.json read them here)."""

    def __init__(self, cells: Sequence[CellResult]) -> None:
        self.cells = {(c.train_env, c.method, c.test_set): c for c in cells}
        self.train_envs = list(dict.fromkeys(c.train_env for c in cells))
        self.methods = list(dict.fromkeys(c.method for c in cells))

    def get(self, env: str, method: str, test_set: str) -> CellResult | None:
        return self.cells.get((env, method, test_set))

    def value(self, env: str, method: str, test_set: str, key: str) -> float:
        cell = self.get(env, method, test_set)
        return float(cell.metrics.get(key, math.nan)) if cell else math.nan

    def reps(self, env: str, method: str, test_set: str, key: str) -> np.ndarray | None:
        cell = self.get(env, method, test_set)
        return None if cell is None else cell.replicates.get(key)

    def seeds(self, env: str, method: str, test_set: str, key: str) -> np.ndarray | None:
        cell = self.get(env, method, test_set)
        return None if cell is None else cell.seed_values.get(key)

    def units(self, test_sets: Sequence[str]) -> int | None:
        """The resampling units of the sets' intervals (the same for every method of a set),
        summed over `test_sets`; None where a set's are not recorded."""
        total = 0
        for ts in test_sets:
            found = [c.metrics.get("bootstrap_units") for c in self.cells.values()
                     if c.test_set == ts]
            value = next((v for v in found if v is not None and math.isfinite(v)), None)
            if value is None:
                return None
            total += int(value)
        return total

    def set_label(self, test_set: str) -> Label:
        """A set's name with its resampling units, `oldtown [170]`, where they are known: the
        units are shown to readers, the CSV column keeps the set's name (scripts key on it)."""
        units = self.units([test_set])
        return Label(test_set, test_set if units is None else f"{test_set} [{units}]")

    def cell(self, env: str, method: str, test_set: str, key: str, direction: int,
             baseline: str | None, level: float) -> Estimate:
        base = (self.reps(env, baseline, test_set, key)
                if baseline is not None and method != baseline else None)
        return estimate(self.value(env, method, test_set, key),
                        self.reps(env, method, test_set, key), base, direction, level,
                        _std(self.seeds(env, method, test_set, key)), self.units([test_set]))

    def average(self, env: str, method: str, test_sets: Sequence[str], key: str) -> float:
        return _mean([self.value(env, method, ts, key) for ts in test_sets])

    def average_reps(self, env: str, method: str, test_sets: Sequence[str],
                     key: str) -> np.ndarray | None:
        per_set = {ts: self.reps(env, method, ts, key) for ts in test_sets}
        if any(r is None or len(r) == 0 for r in per_set.values()):
            return None
        values = {ts: self.value(env, method, ts, key) for ts in test_sets}
        return mean_over_sets(per_set, values)

    def average_cell(self, env: str, method: str, test_sets: Sequence[str], key: str,
                     direction: int, baseline: str | None, level: float) -> Estimate:
        base = (self.average_reps(env, baseline, test_sets, key)
                if baseline is not None and method != baseline else None)
        per_seed = [self.seeds(env, method, ts, key) for ts in test_sets]
        spread = math.nan
        if per_seed and all(v is not None and len(v) for v in per_seed):
            with np.errstate(all="ignore"):
                spread = _std(np.nanmean(np.stack(per_seed), axis=0))
        return estimate(self.average(env, method, test_sets, key),
                        self.average_reps(env, method, test_sets, key), base, direction, level,
                        spread, self.units(test_sets))


def main_table(
    cells: Sequence[CellResult], test_sets: Sequence[str], baseline: str, suffix: str = "",
    title: str = "Table I: place recognition and uncertainty per test set",
    level: float = 0.95,
) -> Table:
    """Table I: for each training environment and method, R@1, AuROC, AuER per test set and
    their average (resampled within every set, then averaged), each with its interval and its
    verdict against `baseline`. `suffix` picks the uncertainty ('' native, '_similarity' the
    cosine score); novel-environment cells are marked, the best value per column and training
    block is bold."""
    index = CellIndex(cells)
    header = ["trained on", "method"]
    labels = [*(index.set_label(ts) for ts in test_sets), "average"]
    for name in labels:
        header += [_column(name, label) for _, label, _ in TABLE1_METRICS]
    table = Table(title, header, [], groups=_metric_groups(labels),
                  subheader=["trained on", "method"]
                  + [label for _ in [*test_sets, "average"] for _, label, _ in TABLE1_METRICS])
    compare = baseline if baseline in index.methods else None
    for env in index.train_envs:
        start = len(table.rows)
        for method in index.methods:
            if not suffix and _native_is_similarity(index, env, method, test_sets):
                table.footnotes[(len(table.rows), 1)] = SAME_AS_SIMILARITY
            row: list[object] = [env, method_label(method)]
            for ts in test_sets:
                cell = index.get(env, method, ts)
                for key, _, direction in TABLE1_METRICS:
                    name = key if key.startswith("recall") else key + suffix
                    if cell is not None and cell.novel:
                        table.marked.add((len(table.rows), len(row)))
                    row.append(index.cell(env, method, ts, name, direction, compare, level))
            for key, _, direction in TABLE1_METRICS:
                name = key if key.startswith("recall") else key + suffix
                row.append(index.average_cell(env, method, test_sets, name, direction, compare,
                                              level))
            table.rows.append(row)
        block = range(start, len(table.rows))
        for col in range(2, len(header)):
            _bold_best(table, block, col, TABLE1_METRICS[(col - 2) % 3][2])
    table.note = ("† marks a novel environment (trained elsewhere). Bold: best per column within a "
                  "training environment. Uncertainty: "
                  + ("similarity-based (−cosine)." if suffix else "each method's native one.")
                  + (" " + VERDICT_NOTE.format(baseline=display_name(baseline)) + UNITS_NOTE
                     if _has_intervals(table) else ""))
    if table.footnotes:
        table.note += (f" {SAME_AS_SIMILARITY.strip()}: the method's native AuROC and AuER "
                       "equal its similarity-based ones on every test set, i.e. its native "
                       "uncertainty ranks the queries as the similarity (−cosine) does.")
    return table


SAME_AS_SIMILARITY = " (= similarity)"


def _metric_groups(names: Sequence[str], per: int = len(TABLE1_METRICS)) -> list[tuple[str, int]]:
    """The two-level header of a table with two label columns, then `per` columns per name."""
    return [("", 2)] + [(name, per) for name in names]


def _native_is_similarity(index: CellIndex, env: str, method: str,
                          test_sets: Sequence[str]) -> bool:
    """Whether `method`'s native AuROC and AuER equal its similarity-based ones on every set
    where both are defined (at least one): its native uncertainty then orders the queries like
    the similarity does, which a reader comparing Table I's rows should know."""
    compared = 0
    for ts in test_sets:
        cell = index.get(env, method, ts)
        if cell is None:
            continue
        for key in ("auroc", "auer"):
            native = cell.metrics.get(key, math.nan)
            similarity = cell.metrics.get(key + "_similarity", math.nan)
            if math.isnan(native) or math.isnan(similarity):
                continue
            if not math.isclose(native, similarity, rel_tol=0, abs_tol=1e-9):
                return False
            compared += 1
    return compared > 0


def _has_intervals(table: Table) -> bool:
    return any(isinstance(v, Estimate) and v.has_interval for row in table.rows for v in row)


ERROR_TYPE_METRICS = (
    ("auroc_incorrect_match", "incorrect match AuROC", +1),
    ("auer_incorrect_match", "incorrect match AuER", -1),
    ("auroc_no_match", "no match AuROC", +1),
    ("auer_no_match", "no match AuER", -1),
)


def error_type_table(
    cells: Sequence[CellResult], test_sets: Sequence[str], baseline: str,
    suffix: str = "", level: float = 0.95,
) -> Table:
    """Table II: AuROC and AuER by error type, averaged over `test_sets` (the in-session ones,
    where both error types occur): the baseline's values, then each method's difference, with
    the paired interval of that difference and its verdict."""
    index = CellIndex(cells)
    header = ["trained on", "method"] + [label for _, label, _ in ERROR_TYPE_METRICS]
    table = Table("Table II: uncertainty by error type, relative to " + display_name(baseline),
                  header, [], groups=_metric_groups(["incorrect match", "no match"], per=2),
                  subheader=["trained on", "method", "AuROC", "AuER", "AuROC", "AuER"])
    for env in index.train_envs:
        if baseline not in index.methods:
            continue
        start = len(table.rows)
        table.rows.append([env, method_label(baseline)] + [
            index.average_cell(env, baseline, test_sets, key + suffix, d, None, level)
            for key, _, d in ERROR_TYPE_METRICS])
        for method in index.methods:
            if method == baseline:
                continue
            row: list[object] = [env, method_label(method, "Δ")]
            for key, _, direction in ERROR_TYPE_METRICS:
                value = (index.average(env, method, test_sets, key + suffix)
                         - index.average(env, baseline, test_sets, key + suffix))
                reps = index.average_reps(env, method, test_sets, key + suffix)
                base = index.average_reps(env, baseline, test_sets, key + suffix)
                row.append(_difference(value, reps, base, direction, level,
                                       index.units(test_sets)))
            table.rows.append(row)
        block = range(start + 1, len(table.rows))
        for col, (_, _, direction) in enumerate(ERROR_TYPE_METRICS, start=2):
            _bold_best(table, block, col, direction, better_than=0.0)
    shown = ", ".join(_shown(index.set_label(t)) for t in test_sets)
    table.note = (f"Averaged over {shown}. Δ rows: method "
                  f"minus {display_name(baseline)} "
                  "(higher AuROC and lower AuER are better); bold: the best improvement, where "
                  "a method improves on the baseline at all.")
    if _has_intervals(table):
        table.note += (" [lo, hi]: 95% paired-bootstrap interval (of the difference in Δ rows);"
                       f" ▲ / ▼: significantly better / worse than {display_name(baseline)}.")
    return table


DIRECTION_METRICS = (
    ("recall@1_same_direction", "same R@1", +1),
    ("recall@1_reverse", "reverse R@1", +1),
    ("auroc_same_direction", "same AuROC", +1),
    ("auroc_reverse", "reverse AuROC", +1),
)


def direction_table(cells: Sequence[CellResult], test_sets: Sequence[str],
                    suffix: str = "") -> Table | None:
    """R@1 and AuROC of the in-session revisits driven the same way and in reverse, per set
    (point values; the sets' counts in the note). None where no set carries headings."""
    index = CellIndex(cells)
    counts = {}
    for ts in test_sets:
        for env in index.train_envs:
            for method in index.methods:
                cell = index.get(env, method, ts)
                if cell is not None and "num_reverse" in cell.metrics:
                    counts[ts] = (int(cell.metrics["num_same_direction"]),
                                  int(cell.metrics["num_reverse"]))
    sets = [ts for ts in test_sets if ts in counts]
    if not sets:
        return None
    labels = [index.set_label(ts) for ts in sets]
    header = ["trained on", "method"] + [_column(ts, label) for ts in labels
                                         for _, label, _ in DIRECTION_METRICS]
    table = Table("In-session revisits by direction: driven the same way or in reverse",
                  header, [], groups=_metric_groups(labels, per=len(DIRECTION_METRICS)),
                  subheader=["trained on", "method"] + [
                      label for _ in sets for _, label, _ in DIRECTION_METRICS])
    for env in index.train_envs:
        start = len(table.rows)
        for method in index.methods:
            row: list[object] = [env, method_label(method)]
            for ts in sets:
                cell = index.get(env, method, ts)
                for key, _, _ in DIRECTION_METRICS:
                    name = key if key.startswith("recall") else key + suffix
                    if cell is not None and cell.novel:
                        table.marked.add((len(table.rows), len(row)))
                    row.append(index.value(env, method, ts, name))
            table.rows.append(row)
        for col in range(2, len(header)):
            _bold_best(table, range(start, len(table.rows)), col, +1)
    table.note = (
        "A revisit is driven in reverse when no earlier scan within the revisit radius was "
        "driven within 90° of its heading. R@1 over that group's revisits; AuROC "
        "of the " + ("similarity-based" if suffix else "native") + " uncertainty telling its "
        "correct top-1s from its wrong ones (no-match queries are in neither group). Revisits "
        "same / reverse: " + ", ".join(f"{ts} {a} / {b}" for ts, (a, b) in counts.items())
        + ". † marks a novel environment; bold: best per column. [n]: the set's resampling "
        "units.")
    return table


def _difference(value: float, reps: np.ndarray | None, base: np.ndarray | None,
                direction: int, level: float, units: int | None = None) -> Estimate:
    """A cell that shows a difference to the baseline: its interval is the paired one (no
    verdict from fewer than `MIN_UNITS` resampling units)."""
    if reps is None or base is None or len(reps) == 0:
        return Estimate(value, signed=True)
    lo, hi = difference_interval(reps, base, level)
    verdict, few = _verdict(lo, hi, direction, units)
    return Estimate(value, lo, hi, lo, hi, verdict, signed=True, few_units=few)


def difference_table(
    cells: Sequence[CellResult], test_sets: Sequence[str], baseline: str,
    level: float = 0.95,
) -> Table:
    """The verdicts in one place: each method minus `baseline` on the average over all test sets
    and over the novel ones (native uncertainty), with the paired interval of the difference."""
    index = CellIndex(cells)
    header = ["trained on", "method"]
    groups = (("all", "all sets"), ("novel", "novel sets"))
    for _, group in groups:
        header += [f"Δ{label} ({group})" for _, label, _ in TABLE1_METRICS]
    base_name = display_name(baseline)
    table = Table(f"Differences to {base_name} (mean over test sets, native uncertainty)",
                  header, [], groups=_metric_groups([group for _, group in groups]),
                  subheader=["trained on", "method"]
                  + [f"Δ{label}" for _ in groups for _, label, _ in TABLE1_METRICS])
    for env in index.train_envs:
        if baseline not in index.methods:
            continue
        novel = [ts for ts in test_sets if (c := index.get(env, baseline, ts)) and c.novel]
        for method in index.methods:
            if method == baseline:
                continue
            row: list[object] = [env, method_label(method)]
            for which, _ in groups:
                sets = list(test_sets) if which == "all" else novel
                for key, _, direction in TABLE1_METRICS:
                    value = (index.average(env, method, sets, key)
                             - index.average(env, baseline, sets, key)) if sets else math.nan
                    row.append(_difference(value, index.average_reps(env, method, sets, key),
                                           index.average_reps(env, baseline, sets, key),
                                           direction, level, index.units(sets)) if sets
                               else Estimate(math.nan, signed=True))
            table.rows.append(row)
    table.note = (f"Each cell: method minus {base_name}, [lo, hi] the 95% paired-bootstrap "
                  f"interval of the difference; ▲ / ▼: significantly better / worse (higher R@1 "
                  "and AuROC, lower AuER, are better); no mark: this benchmark cannot separate "
                  f"the method from {base_name} on that metric, or the sets hold fewer than "
                  f"{MIN_UNITS} resampling units in all. Sets [resampling units]: "
                  + ", ".join(_shown(index.set_label(t)) for t in test_sets) + ".")
    return table


def summary_table(cells: Sequence[CellResult], test_sets: Sequence[str], baseline: str,
                  runtimes: Sequence[dict] = (), level: float = 0.95) -> Table:
    """The verdict in one table: each method's mean R@1, AuROC and AuER over all test sets and
    over the novel ones, with intervals and ▲ / ▼ against `baseline`, and its cost per query.
    Small enough for the report's first screen: no column that is the same in every row (the
    training set when there is one, the novel group when no set is novel)."""
    index = CellIndex(cells)
    ms = {r.get("name", r["method"]): float(r["ms_per_query"]) for r in runtimes}
    compare = baseline if baseline in index.methods else None
    novel = {env: [ts for ts in test_sets if any(
        (c := index.get(env, m, ts)) is not None and c.novel for m in index.methods)]
        for env in index.train_envs}
    groups = [("all", "all sets")] + ([("novel", "novel sets")] if any(novel.values()) else [])
    by_env = len(index.train_envs) > 1
    labels = (["trained on"] if by_env else []) + ["method"]
    header = list(labels)
    for _, name in groups:
        header += [f"{label} ({name})" for _, label, _ in TABLE1_METRICS]
    cost = [] if not ms else ["ms/query", Label(f"cost vs {baseline}",
                                                f"× {display_name(baseline)}")]
    header += cost
    table = Table("Mean over the test sets, native uncertainty", header, [],
                  groups=[("", len(labels))] + [(name, len(TABLE1_METRICS)) for _, name in groups]
                  + ([("cost per query", len(cost))] if cost else []),
                  subheader=labels + [label for _ in groups for _, label, _ in TABLE1_METRICS]
                  + (["ms", Label(f"vs {baseline}", f"× {display_name(baseline)}")]
                     if cost else []))
    for env in index.train_envs:
        start = len(table.rows)
        for method in index.methods:
            row: list[object] = ([env] if by_env else []) + [method_label(method)]
            for which, _ in groups:
                sets = list(test_sets) if which == "all" else novel[env]
                for key, _, direction in TABLE1_METRICS:
                    row.append(index.average_cell(env, method, sets, key, direction, compare,
                                                  level) if sets else math.nan)
            if cost:
                row += [ms.get(method, math.nan),
                        ms.get(method, math.nan) / ms[baseline] if baseline in ms else math.nan]
            table.rows.append(row)
        for col in range(len(labels), len(labels) + len(groups) * len(TABLE1_METRICS)):
            direction = TABLE1_METRICS[(col - len(labels)) % len(TABLE1_METRICS)][2]
            _bold_best(table, range(start, len(table.rows)), col, direction)
    shown = display_name(baseline)
    table.note = (f"Bold: best per column. [lo, hi]: 95% paired-bootstrap interval; ▲ / ▼: "
                  f"better / worse than {shown} (the paired interval of the difference excludes "
                  "0). Novel sets: environments the method was not trained on."
                  + (f" Cost: median ms per query at batch 1 and its multiple of {shown}'s."
                     if cost else "")
                  + ("" if by_env else f" Trained on {index.train_envs[0]}."
                     if index.train_envs else ""))
    return table


CLOSURE_METRICS = (("recall@1", "R@1", +1), ("recall@100%precision", "R@100%P", +1),
                   ("auroc", "AuROC", +1))


def loop_closure_table(cells: Sequence[CellResult], test_sets: Sequence[str], baseline: str,
                       level: float = 0.95) -> Table | None:
    """Loop closure on the in-session sets: per set R@1, recall at 100% precision (accepting
    the most certain closures while every accepted one is right; over the revisits) and AuROC,
    with intervals and verdicts against `baseline`; a verified row (`<method>+verify`) also gets
    its gain over its own unverified method in recall at 100% precision, averaged over the
    sets, with the paired interval. None without in-session sets."""
    if not test_sets:
        return None
    index = CellIndex(cells)
    labels = [index.set_label(ts) for ts in test_sets]
    header = ["trained on", "method"] + [_column(ts, label) for ts in labels
                                         for _, label, _ in CLOSURE_METRICS]
    header.append("ΔR@100%P vs unverified")
    table = Table("Loop closure on the in-session sets", header, [],
                  groups=_metric_groups(labels, per=len(CLOSURE_METRICS)) + [("", 1)],
                  subheader=["trained on", "method"]
                  + [label for _ in test_sets for _, label, _ in CLOSURE_METRICS]
                  + ["ΔR@100%P vs unverified"])
    compare = baseline if baseline in index.methods else None
    key = "recall@100%precision"
    for env in index.train_envs:
        start = len(table.rows)
        for method in index.methods:
            row: list[object] = [env, method_label(method)]
            for ts in test_sets:
                for metric, _, direction in CLOSURE_METRICS:
                    row.append(index.cell(env, method, ts, metric, direction, compare, level))
            plain = method.removesuffix(VERIFIED)
            if method.endswith(VERIFIED) and plain in index.methods:
                value = index.average(env, method, test_sets, key) - index.average(
                    env, plain, test_sets, key)
                row.append(_difference(value, index.average_reps(env, method, test_sets, key),
                                       index.average_reps(env, plain, test_sets, key), +1,
                                       level, index.units(test_sets)))
            else:
                row.append("")
            table.rows.append(row)
        for col in range(2, len(header) - 1):
            _bold_best(table, range(start, len(table.rows)), col, +1)
    table.note = ("Recall at 100% precision (R@100%P): sweeping the threshold on each method's "
                  "native uncertainty, the largest share of the revisits accepted while every "
                  "accepted closure is right (0 when the most certain is wrong); what a robot's "
                  "map lives by. `+verify`: the method's candidates registered to the query "
                  "geometrically (docs/localization.md). The last column: a verified row minus "
                  "its unverified method, averaged over the sets, with the paired interval. "
                  + VERDICT_NOTE.format(baseline=display_name(baseline)) + UNITS_NOTE)
    return table


def calibration_table(cells: Sequence[CellResult], test_sets: Sequence[str]) -> Table | None:
    """The calibration of every method whose uncertainty is P(top-1 wrong): per set its ECE,
    the 95% band a perfectly calibrated model with the same predictions scores, and whether
    the ECE lies inside it. None when no method reports an ECE."""
    index = CellIndex(cells)
    rows: list[list[object]] = []
    for env in index.train_envs:
        for method in index.methods:
            row: list[object] = [env, method_label(method)]
            for ts in test_sets:
                cell = index.get(env, method, ts)
                ece = cell.metrics.get("ece", math.nan) if cell else math.nan
                lo = cell.metrics.get("ece_calibrated_lo", math.nan) if cell else math.nan
                hi = cell.metrics.get("ece_calibrated_hi", math.nan) if cell else math.nan
                if math.isnan(ece) or math.isnan(hi):
                    row.append(ece)
                    continue
                verdict = "calibrated" if ece <= hi else "✗"
                row.append(f"{ece:.1f} [{lo:.1f}, {hi:.1f}] {verdict}")
            if any(not (isinstance(v, float) and math.isnan(v)) for v in row[2:]):
                rows.append(row)
    if not rows:
        return None
    return Table("Calibration of P(correct) (ECE, %, 15 equal-mass bins)",
                 ["trained on", "method", *map(index.set_label, test_sets)], rows,
                 note="[lo, hi]: the 95% band of the ECE a perfectly calibrated model with the "
                      "same predictions scores on this set (labels drawn from its own "
                      "probabilities): ECE is biased upwards on finite sets, so only an ECE "
                      "above the band shows miscalibration. calibrated: inside the band; ✗: "
                      "above it. The reliability figure shows where.")


def degeneracy_table(checks: Mapping[tuple[str, str, str], Mapping[str, object]],
                     test_sets: Sequence[str]) -> Table:
    """The degeneracy check of every checked method's native uncertainty on every test set:
    the Spearman correlation with the descriptor's L1 norm, 'constant', and a ✗ where flagged."""
    header = ["trained on", "method", *test_sets]
    rows: list[list[object]] = []
    keys = list(dict.fromkeys((env, method) for env, method, _ in checks))
    for env, method in keys:
        results = [checks.get((env, method, ts)) for ts in test_sets]
        if not any(r and r.get("checked") for r in results):
            continue
        row: list[object] = [env, method_label(method)]
        for r in results:
            if not r or not r.get("checked"):
                row.append("–")
                continue
            rho = r.get("spearman_l1")
            text = "constant" if "constant" in str(r.get("reason")) else (
                "ρ n/a" if rho is None else f"ρ {rho:+.2f}")
            row.append(text + (" ✗" if r.get("degenerate") else ""))
        rows.append(row)
    return Table("Degeneracy check of the native uncertainties", header, rows,
                 note="ρ: Spearman rank correlation of the method's native uncertainty with the "
                      "L1 norm of its (mean) query descriptor. ✗: degenerate on that set, i.e. "
                      "nearly constant (one value holds at least half of the queries) or "
                      "|ρ| > 0.9, a near-monotone "
                      "function of the norm rather than of the match. Methods whose native "
                      "uncertainty is their similarity are not checked.")


def _runtime_label(row: Mapping[str, object]) -> Label:
    """A run-time row's label: its own (`ensemble5`, members counted) in the CSV, the method's
    display name elsewhere."""
    return Label(str(row["method"]), display_name(str(row.get("name", row["method"]))))


def runtime_table(runtimes: Sequence[dict], machine: str) -> Table:
    """Table III: queries per second and milliseconds per query at batch 1: the median, and
    where the rows have it (`ms_per_query_p25` / `_p75`) the interquartile range in brackets."""
    def ms(r: dict) -> Estimate:
        return Estimate(float(r["ms_per_query"]), float(r.get("ms_per_query_p25", math.nan)),
                        float(r.get("ms_per_query_p75", math.nan)))

    rows: list[list[object]] = [[_runtime_label(r), float(r["queries_per_s"]), ms(r)]
                                for r in runtimes]
    note = "Embedding one query and retrieving it against the database."
    if any(isinstance(r[2], Estimate) and r[2].has_interval for r in rows):
        note += (" ms/query: the median over every timed query, [25th, 75th percentile] "
                 "(its interquartile range) beside it.")
    return Table(f"Table III: run time per query at batch 1 on {machine}",
                 ["method", "queries/s", "ms/query"], rows, note=note)


def cost_benefit_table(
    cells: Sequence[CellResult], runtimes: Sequence[dict], baseline: str,
    reference: str | None, level: float = 0.95,
) -> Table:
    """Uncertainty per cost: each method's native AuROC averaged over the test sets, its gain
    over `baseline`, that gain as a share of `reference`'s gain, and its cost per query as a
    multiple of the baseline's (the goal for a sampling-free method: >= 80% of Ensembles'
    gain at <= 1.3x Standard's cost). The first three carry paired intervals; the share is
    'n/a' (footnoted) where the reference's own gain is within `NEAR_ZERO_GAIN` points of zero
    and left out ('–') where it is not significant, since a share of a gain that may be zero
    means nothing."""
    ms = {r.get("name", r["method"]): float(r["ms_per_query"]) for r in runtimes}
    labels = {r.get("name", r["method"]): _runtime_label(r) for r in runtimes}
    index = CellIndex(cells)
    base_name, ref_name = display_name(baseline), display_name(str(reference))
    header = ["trained on", "method", "mean AuROC", "gain",
              Label(f"share of {reference}'s gain", f"share of {ref_name}'s gain"),
              "ms/query", Label(f"cost vs {baseline}", f"cost vs {base_name}")]
    table = Table("Uncertainty gain per cost", header, [])
    near_zero: list[str] = []  # the training environments where the share is n/a
    for env in index.train_envs:
        sets = list(dict.fromkeys(c.test_set for c in cells if c.train_env == env))
        base = index.average(env, baseline, sets, "auroc")
        base_reps = index.average_reps(env, baseline, sets, "auroc")
        ref_gain = index.average(env, reference, sets, "auroc") - base
        ref_reps = index.average_reps(env, reference, sets, "auroc")
        ref_gain_reps = None if ref_reps is None or base_reps is None else ref_reps - base_reps
        ref_separated = ref_gain_reps is None or not _includes_zero(ref_gain_reps, level)
        for method in index.methods:
            auroc = index.average_cell(env, method, sets, "auroc", +1, None, level)
            reps = index.average_reps(env, method, sets, "auroc")
            gain = auroc.value - base
            gain_cell = (Estimate(0.0, signed=True) if method == baseline
                         else _difference(gain, reps, base_reps, +1, level, index.units(sets)))
            share = math.nan
            share_cell: object = math.nan
            if abs(ref_gain) < NEAR_ZERO_GAIN:  # False for NaN (no reference): '–'
                share_cell = NOT_APPLICABLE
                table.footnotes[(len(table.rows), 4)] = NEAR_ZERO_MARK
                near_zero.append(f"{env} ({ref_gain:+.1f})")
            elif not math.isnan(ref_gain) and ref_separated:
                share = 100 * gain / ref_gain
                share_cell = share
                if reps is not None and ref_gain_reps is not None and method != baseline:
                    with np.errstate(divide="ignore", invalid="ignore"):
                        ratio = 100 * (reps - base_reps) / ref_gain_reps
                    share_cell = estimate(share, ratio, level=level)
            cost = ms.get(method, math.nan)
            ratio_cost = cost / ms[baseline] if baseline in ms else math.nan
            table.rows.append([env, labels.get(method, method_label(method)), auroc, gain_cell,
                               share_cell, cost, ratio_cost])
    table.note = (f"Mean over the test sets of each method's native AuROC; gain and share relative "
                  f"to {base_name} and {ref_name} (share '–' where {ref_name}'s gain is not "
                  "significant); cost from Table III.")
    if _has_intervals(table):
        table.note += (" [lo, hi]: 95% paired-bootstrap intervals; ▲ / ▼: gain significantly "
                       "above / below 0.")
    if near_zero:
        table.note += (f" {NOT_APPLICABLE}{NEAR_ZERO_MARK}: {ref_name}'s own gain over "
                       f"{base_name} is within ±{NEAR_ZERO_GAIN} AuROC points of zero (trained on "
                       f"{', '.join(dict.fromkeys(near_zero))}), so a share of it would not be "
                       "meaningful: dividing by so small a gain turns a fraction of a point into "
                       "hundreds of percent, of either sign.")
    return table


# Below this many AuROC points the reference's gain is no yardstick: a share of it explodes
# (a gain of 0.1 makes 0.7 points read as 700%) and its sign is arbitrary.
NEAR_ZERO_GAIN = 0.5


class NotApplicable(float):
    """A NaN that the renderers show as 'n/a' (a value that exists but would mislead) and the
    CSV as nan, so its column stays numeric for `ualpr.benchmark.combine`."""

    def __new__(cls) -> NotApplicable:
        return super().__new__(cls, math.nan)

    def __repr__(self) -> str:
        return "n/a"

    __str__ = __repr__


NOT_APPLICABLE = NotApplicable()
NEAR_ZERO_MARK = "‡"


def _includes_zero(reps: np.ndarray, level: float) -> bool:
    lo, hi = percentile_interval(reps, level)
    return not (lo > 0 or hi < 0)


# --------------------------------------------------------------------------- renderers
MARKS = {1: "▲", -1: "▼", 0: ""}


def _interval_text(e: Estimate) -> str:
    """` ±std [lo, hi]`, each part where known (a difference's bounds signed)."""
    spread = "" if math.isnan(e.spread) else f" ±{e.spread:.1f}"
    f = "+.1f" if e.signed else ".1f"
    return spread + (f" [{e.lo:{f}}, {e.hi:{f}}]" if e.has_interval else "")


def _cell_text(value: object) -> str:
    """A cell as plain text: `82.6 [79.1, 85.3]▲` (value, interval, verdict)."""
    text = _fmt(value)
    if isinstance(value, Estimate) and not math.isnan(value.value):
        text += _interval_text(value) + MARKS[value.verdict]
    return text


def _marks(table: Table, r: int, c: int) -> str:
    """The novel-environment dagger and the footnote marker of a cell, as plain text."""
    return ("†" if (r, c) in table.marked else "") + table.footnotes.get((r, c), "")


def _numeric(table: Table, col: int) -> bool:
    return any(isinstance(row[col], (float, Estimate)) for row in table.rows)


def to_markdown(table: Table) -> str:
    def cell(r: int, c: int, v: object) -> str:
        text = _fmt(v) + _marks(table, r, c)
        text = f"**{text}**" if (r, c) in table.bold else text
        if isinstance(v, Estimate) and not math.isnan(v.value):
            text += _interval_text(v) + MARKS[v.verdict]
        return text

    lines = [f"**{table.title}**", "", "| " + " | ".join(map(_shown, table.header)) + " |",
             "|" + "|".join("---:" if _numeric(table, i) else "---"
                            for i in range(len(table.header))) + "|"]
    for r, row in enumerate(table.rows):
        lines.append("| " + " | ".join(cell(r, c, v) for c, v in enumerate(row)) + " |")
    if table.note:
        lines += ["", table.note]
    return "\n".join(lines) + "\n"


def to_csv(table: Table) -> str:
    """Values, and for cells with intervals `<column>_lo` / `_hi` (and `_diff_lo` / `_diff_hi`
    for the paired difference to the baseline, `_std` over seeds) right after the column."""
    def has(col: int, attr: str) -> bool:
        return any(isinstance(row[col], Estimate) and math.isfinite(getattr(row[col], attr))
                   for row in table.rows)

    extras = {c: [a for a in ("lo", "hi", "diff_lo", "diff_hi", "spread") if has(c, a)]
              for c in range(len(table.header))}
    names = {"lo": "_lo", "hi": "_hi", "diff_lo": "_diff_lo", "diff_hi": "_diff_hi",
             "spread": "_std"}

    def number(v: object) -> object:
        v = _value(v)
        return f"{v:.4f}" if isinstance(v, float) else v

    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    header = []
    for c, h in enumerate(table.header):
        header += [h] + [h + names[a] for a in extras[c]]
    writer.writerow(header)
    for row in table.rows:
        out = []
        for c, v in enumerate(row):
            out.append(number(v))
            out += [number(getattr(v, a)) if isinstance(v, Estimate) else "" for a in extras[c]]
        writer.writerow(out)
    return buf.getvalue()


def _has_groups(table: Table) -> bool:
    n = len(table.header)
    return bool(table.groups) and sum(span for _, span in table.groups) == n \
        and len(table.subheader) == n


def _html_header(table: Table) -> str:
    """The header rows: with `groups`, each group's name over its columns and the short labels
    under it (an ungrouped column spans both rows); else the flat header."""
    import html

    def th(text: object, attrs: str = "") -> str:
        return f"<th{attrs}>{html.escape(_shown(text))}</th>"

    if not _has_groups(table):
        return "<tr>" + "".join(th(h) for h in table.header) + "</tr>"
    top, below, col = [], [], 0
    for name, span in table.groups:
        if name:
            top.append(th(name, f" colspan='{span}'"))
            below += [th(h) for h in table.subheader[col:col + span]]
        else:
            top += [th(h, " rowspan='2'") for h in table.subheader[col:col + span]]
        col += span
    return f"<tr>{''.join(top)}</tr><tr>{''.join(below)}</tr>"


def to_html(table: Table) -> str:
    """The table inside a horizontal scroll container (its style inline, so it holds without
    the report's stylesheet): a wide table scrolls instead of overflowing the page."""
    import html

    def cell(r: int, c: int, v: object) -> str:
        text = html.escape(_fmt(v) + _marks(table, r, c))
        if (r, c) in table.bold:
            text = f"<b>{text}</b>"
        if isinstance(v, Estimate) and not math.isnan(v.value):
            if _interval_text(v):
                text += f"<span class='ci'>{html.escape(_interval_text(v))}</span>"
            if v.verdict:
                kind = "better" if v.verdict > 0 else "worse"
                text += f"<span class='{kind}'>{MARKS[v.verdict]}</span>"
        align = ' class="num"' if _numeric(table, c) else ""
        return f"<td{align}>{text}</td>"

    head = _html_header(table)
    body = "\n".join(
        "<tr>" + "".join(cell(r, c, v) for c, v in enumerate(row)) + "</tr>"
        for r, row in enumerate(table.rows)
    )
    note = f"<p class='note'>{html.escape(table.note)}</p>" if table.note else ""
    return (f"<h3>{html.escape(table.title)}</h3>\n"
            '<div class="table-scroll" style="overflow-x:auto"><table>\n'
            f"<thead>{head}</thead>\n<tbody>\n{body}\n</tbody></table></div>\n"
            f"{note}\n")

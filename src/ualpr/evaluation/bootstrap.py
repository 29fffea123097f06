"""Paired bootstrap confidence intervals for the metrics of per-query tables.

A benchmark exists to rank methods, and with 60 revisit queries ten AuROC points can be noise.
Every interval here is a percentile bootstrap computed from the per-query table alone, so
`queries.csv` reproduces it offline:

* **Resampling unit.** Cross-run: the query submap, with all of its (query, database run) rows,
  which share one descriptor. In-session: contiguous blocks of `block_s` seconds of query time;
  neighbouring scans see the same place, and a scan-level bootstrap would make the intervals
  too narrow.
* **Paired.** The resamples of a set depend only on the seed and the set's name, so every method
  evaluated on the set sees the same resamples, and the difference between two methods gets its
  own interval: that of the per-resample difference.
* **Exact.** A resample is a vector of row weights (how often each row's unit was drawn). One sort
  of U serves every resample, and a replicate equals the metric of the materialised resample
  (each row repeated by its weight) exactly, tie handling included.

Intervals are percentile intervals at `level` (95%): simple, transformation-respecting, and
what the reader expects; an interval is NaN when fewer than `level` of the replicates define
the metric (e.g. AuROC where most resamples hold no error).
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from ualpr.errors import DataFormatError, UalprError
from ualpr.evaluation.table import QueryTable

__all__ = [
    "BootstrapOptions",
    "Resampler",
    "difference_interval",
    "percentile_interval",
    "pool_seeds",
    "replicates",
    "summary_intervals",
    "weighted_recall_at_1",
    "weighted_uncertainty_metrics",
]

# The metrics that carry intervals: Table I's, and Table II's error-type split, and loop
# closure's recall at 100% precision.
INTERVAL_METRICS = ("recall@1", "auroc", "auer", "recall@100%precision")
ERROR_TYPE_METRICS = ("auroc_incorrect_match", "auer_incorrect_match", "auroc_no_match",
                      "auer_no_match")


@dataclass(frozen=True)
class BootstrapOptions:
    """How intervals are computed: `resamples` (0: none), the `seed` of the resamples, the
    in-session block length `block_s` in seconds and the confidence `level`."""

    resamples: int = 1000
    seed: int = 0
    block_s: float = 30.0
    level: float = 0.95

    def __post_init__(self) -> None:
        if not isinstance(self.resamples, int) or self.resamples < 0:
            raise UalprError(f"--bootstrap must be an integer >= 0, got {self.resamples}")
        if not (math.isfinite(self.block_s) and self.block_s > 0):
            raise UalprError(f"--block-seconds must be a positive number, got {self.block_s}")
        if not 0 < self.level < 1:
            raise UalprError(f"the confidence level must lie in (0, 1), got {self.level}")


# --------------------------------------------------------------------------- resampling units
def resampling_units(table: QueryTable, block_s: float = 30.0) -> np.ndarray:
    """An integer unit per row, 0..U-1: the query submap (cross-run) or the `block_s`-second
    block of query time counted from the set's first query (in-session), per set name."""
    n = len(table)
    if n == 0:
        return np.zeros(0, np.int64)
    insession = table.protocol == "insession"
    kind = insession.astype(np.int64)
    first = np.where(insession, 0, table.query_run)
    second = table.query_index.copy()
    if insession.any():
        times = table.query_time_s[insession]
        if not np.isfinite(times).all():
            raise DataFormatError(
                f"set {table.set_name[insession][0]!r}: in-session rows without query_time_s "
                "(a table written before intervals existed); evaluate it again")
        blocks = np.zeros(int(insession.sum()), np.int64)
        names = table.set_name[insession]
        for name in np.unique(names):
            rows = names == name
            blocks[rows] = np.floor((times[rows] - times[rows].min()) / block_s).astype(np.int64)
        second[insession] = blocks
    _, set_id = np.unique(table.set_name, return_inverse=True)
    keys = np.stack([set_id.reshape(-1), kind, first, second], axis=1)
    _, units = np.unique(keys, axis=0, return_inverse=True)
    return units.reshape(-1).astype(np.int64)


def _row_keys(table: QueryTable) -> np.ndarray:
    """What identifies a row across methods: set, database run, query run, query index."""
    _, set_id = np.unique(table.set_name, return_inverse=True)
    return np.stack([set_id.reshape(-1), table.db_run, table.query_run, table.query_index],
                    axis=1)


def _set_seed(seed: int, table: QueryTable) -> np.random.SeedSequence:
    names = "\0".join(sorted(set(table.set_name.tolist())))
    return np.random.SeedSequence([int(seed), zlib.crc32(names.encode())])


class Resampler:
    """The bootstrap resamples of one evaluation set, shared by every method evaluated on it.

    Built from one method's table (the reference); `weights` yields row weights for a table of
    the same rows, in the reference's row order or any other (`align` maps them).
    """

    def __init__(self, reference: QueryTable, options: BootstrapOptions = BootstrapOptions()):
        self.options = options
        self.keys = _row_keys(reference)
        self.units = resampling_units(reference, options.block_s)
        num_units = int(self.units.max()) + 1 if len(self.units) else 0
        self.num_units = num_units
        rng = np.random.default_rng(_set_seed(options.seed, reference))
        b = options.resamples
        if num_units == 0 or b == 0:
            self.counts = np.zeros((b, num_units), np.int32)
            return
        # Draw `num_units` units with replacement per resample; count each unit's draws.
        draws = rng.integers(0, num_units, size=(b, num_units))
        flat = (draws + np.arange(b)[:, None] * num_units).reshape(-1)
        self.counts = np.bincount(flat, minlength=b * num_units).reshape(b, num_units)
        self.counts = self.counts.astype(np.int32)

    @property
    def resamples(self) -> int:
        return self.options.resamples

    def align(self, table: QueryTable) -> np.ndarray:
        """For each row of the reference, the row of `table` with the same key. The methods of
        one set are evaluated on the same rows; a table that is not raises `DataFormatError`."""
        keys = _row_keys(table)
        if len(keys) == len(self.keys) and np.array_equal(keys, self.keys):
            return np.arange(len(keys))
        if len(keys) != len(self.keys):
            raise DataFormatError(f"set {_name(table)!r}: {len(keys)} rows where the other "
                                  f"methods have {len(self.keys)}; were they evaluated with "
                                  "the same protocol?")
        ref = {tuple(k): i for i, k in enumerate(keys.tolist())}
        try:
            return np.array([ref[tuple(k)] for k in self.keys.tolist()], np.int64)
        except KeyError:
            raise DataFormatError(f"set {_name(table)!r}: its rows are not those of the other "
                                  "methods (different queries); evaluate them alike") from None

    def weights(self, chunk: int = 250) -> Iterator[np.ndarray]:
        """Row weights (b, n) in the reference's row order, `chunk` resamples at a time."""
        for start in range(0, self.resamples, chunk):
            yield self.counts[start:start + chunk][:, self.units].astype(np.float64)


def _name(table: QueryTable) -> str:
    return str(table.set_name[0]) if len(table) else "?"


# --------------------------------------------------------------------------- weighted metrics
def weighted_uncertainty_metrics(
    correct: np.ndarray, uncertainty: np.ndarray, weights: np.ndarray,
) -> dict[str, np.ndarray]:
    """AuROC and exact AuER (in %) of every resample at once: `weights` (B, n) row weights.

    The formulas are those of `ualpr.evaluation.metrics` on tie groups of U, with each group's
    size and error count summed over the weights, so resample b gives exactly the metric of the
    rows repeated `weights[b]` times. NaN where a resample leaves the metric undefined.
    """
    c = np.asarray(correct, bool)
    u = np.asarray(uncertainty, np.float64)
    w = np.atleast_2d(np.asarray(weights, np.float64))
    b = w.shape[0]
    if c.size == 0:
        nan = np.full(b, np.nan)
        return {"auroc": nan, "auer": nan.copy()}
    order = np.argsort(u, kind="stable")
    sorted_u = u[order]
    starts = np.flatnonzero(np.r_[True, sorted_u[1:] != sorted_u[:-1]])
    w = w[:, order]
    err = (~c[order]).astype(np.float64)
    count = np.add.reduceat(w, starts, axis=1)  # (B, G): queries per tie group
    errors = np.add.reduceat(w * err, starts, axis=1)
    return {"auroc": _weighted_auroc(count, errors), "auer": _weighted_auer(count, errors)}


def _weighted_auroc(count: np.ndarray, errors: np.ndarray) -> np.ndarray:
    pos = count - errors
    num_pos, num_neg = pos.sum(axis=1), errors.sum(axis=1)
    neg_after = num_neg[:, None] - np.cumsum(errors, axis=1)
    # each correct query beats every error of a later (more uncertain) group, half-beats ties
    wins = (pos * (2.0 * neg_after + errors)).sum(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = 100.0 * wins / (2.0 * num_pos * num_neg)
    out[(num_pos == 0) | (num_neg == 0)] = np.nan
    return out


def _weighted_auer(count: np.ndarray, errors: np.ndarray) -> np.ndarray:
    kept = np.cumsum(count, axis=1)
    err_kept = np.cumsum(errors, axis=1)
    start, err_start = kept - count, err_kept - errors
    present = count > 0
    slope = np.where(present, errors / np.where(present, count, 1.0), 0.0)
    intercept = err_start - start * slope
    later = present & (start > 0)
    log_term = np.where(later, intercept * np.log1p(count / np.where(start > 0, start, 1.0)),
                        0.0)
    total = kept[:, -1]
    with np.errstate(divide="ignore", invalid="ignore"):
        out = 100.0 * (err_kept[:, -1] + log_term.sum(axis=1)) / total
    out[total == 0] = np.nan
    return out


def weighted_recall_at_1(table: QueryTable, weights: np.ndarray) -> np.ndarray:
    """Recall@1 in % of every resample, as `summarize` computes it: per (database run, query
    run) pair over the rows with a true match, then the mean over the pairs present."""
    w = np.atleast_2d(np.asarray(weights, np.float64))
    matched = table.has_true_match
    if not matched.any():
        return np.full(w.shape[0], np.nan)
    pair = table.pair_ids()[matched]
    hit = (table.first_correct_rank[matched] == 0).astype(np.float64)
    order = np.argsort(pair, kind="stable")
    starts = np.flatnonzero(np.r_[True, pair[order][1:] != pair[order][:-1]])
    wm = w[:, matched][:, order]
    size = np.add.reduceat(wm, starts, axis=1)
    hits = np.add.reduceat(wm * hit[order], starts, axis=1)
    present = size > 0
    per_pair = np.where(present, hits / np.where(present, size, 1.0), 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = 100.0 * per_pair.sum(axis=1) / present.sum(axis=1)
    out[present.sum(axis=1) == 0] = np.nan
    return out


def weighted_recall_at_full_precision(correct: np.ndarray, has_true_match: np.ndarray,
                                      uncertainty: np.ndarray, weights: np.ndarray,
                                      ) -> np.ndarray:
    """Recall at 100% precision (%) of every resample at once, as
    `metrics.recall_at_precision`: accept the tie groups of U in order while no accepted row is
    wrong; the recall is their weight of right rows over the weight of rows with a true match.
    NaN where a resample holds no row with a true match."""
    c = np.asarray(correct, bool)
    u = np.asarray(uncertainty, np.float64)
    w = np.atleast_2d(np.asarray(weights, np.float64))
    if c.size == 0:
        return np.full(w.shape[0], np.nan)
    order = np.argsort(u, kind="stable")
    sorted_u = u[order]
    starts = np.flatnonzero(np.r_[True, sorted_u[1:] != sorted_u[:-1]])
    w_sorted = w[:, order]
    right = np.add.reduceat(w_sorted * c[order], starts, axis=1)
    wrong = np.add.reduceat(w_sorted * ~c[order], starts, axis=1)
    accepted = np.cumsum(wrong, axis=1) == 0  # a prefix of the groups
    total = (w * np.asarray(has_true_match, bool)).sum(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = 100.0 * (right * accepted).sum(axis=1) / total
    out[total == 0] = np.nan
    return out


def _table_statistics(table: QueryTable, weights: np.ndarray) -> dict[str, np.ndarray]:
    out = {"recall@1": weighted_recall_at_1(table, weights)}
    c, m = table.correct, table.has_true_match
    for suffix, u in (("", table.uncertainty), ("_similarity", table.uncertainty_similarity)):
        for key, value in weighted_uncertainty_metrics(c, u, weights).items():
            out[key + suffix] = value
        out["recall@100%precision" + suffix] = weighted_recall_at_full_precision(c, m, u,
                                                                                weights)
        for name, errors in (("incorrect_match", ~c & m), ("no_match", ~m)):
            keep = c | errors
            split = weighted_uncertainty_metrics(c[keep], u[keep], weights[:, keep])
            if not errors.any():  # no error of this type at all: undefined, as in summarize
                split = {k: np.full(len(weights), np.nan) for k in split}
            for key, value in split.items():
                out[f"{key}_{name}{suffix}"] = value
    return out


def replicates(table: QueryTable, resampler: Resampler) -> dict[str, np.ndarray]:
    """Every interval metric of `table` on each of the resampler's resamples: {metric: (B,)}.

    Keys: recall@1; auroc, auer and the four error-type metrics, each also with `_similarity`.
    """
    table = table.select(resampler.align(table))
    chunks = list(resampler.weights()) or [np.zeros((0, len(table)))]
    parts = [_table_statistics(table, weights) for weights in chunks]
    return {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}


# --------------------------------------------------------------------------- intervals
def percentile_interval(values: np.ndarray, level: float = 0.95) -> tuple[float, float]:
    """The central `level` percentile interval of bootstrap replicates; NaN when fewer than
    `level` of them are defined (or there are none)."""
    values = np.asarray(values, np.float64)
    finite = values[np.isfinite(values)]
    if values.size == 0 or finite.size < level * values.size:
        return math.nan, math.nan
    tail = 50.0 * (1.0 - level)
    lo, hi = np.percentile(finite, [tail, 100.0 - tail])
    return float(lo), float(hi)


def difference_interval(a: np.ndarray, b: np.ndarray, level: float = 0.95) -> tuple[float, float]:
    """The interval of a - b over paired replicates (the same resamples for both)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape:
        raise ValueError(f"paired replicates must have one shape, got {a.shape} and {b.shape}")
    return percentile_interval(a - b, level)


def pool_seeds(per_seed: Sequence[np.ndarray], seed: int = 0) -> np.ndarray:
    """Replicates of the mean over seeds that include the variation between seeds.

    `per_seed[s][b]` is replicate b of one seed's run, all seeds resampling the same queries
    (the test sets do not depend on the benchmark seed). Replicate b of the pooled mean draws
    S seeds with replacement and averages their b-th replicates: seeds resampled, then queries
    (the same query resample for every seed drawn, since the queries are shared).
    """
    reps = np.stack([np.asarray(r, np.float64) for r in per_seed])  # (S, B)
    num_seeds, b = reps.shape
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5EED]))
    drawn = rng.integers(0, num_seeds, size=(b, num_seeds))
    return reps[drawn, np.arange(b)[:, None]].mean(axis=1)


def summary_intervals(table: QueryTable, options: BootstrapOptions = BootstrapOptions(),
                      ) -> dict[str, list[float] | int | float | None]:
    """The `*_ci` entries of metrics.json: `[lo, hi]` of every interval metric (native and
    `_similarity`), plus how they were computed."""
    if options.resamples == 0:
        return {}
    resampler = Resampler(table, options)
    out: dict[str, list[float] | int | float | None] = {}
    for key, values in replicates(table, resampler).items():
        lo, hi = percentile_interval(values, options.level)
        out[f"{key}_ci"] = [lo, hi]
    out.update(bootstrap_resamples=options.resamples, bootstrap_seed=options.seed,
               bootstrap_units=resampler.num_units,
               bootstrap_block_s=options.block_s if (table.protocol == "insession").any()
               else None, confidence_level=options.level)
    return out


def mean_over_sets(per_set: Mapping[str, np.ndarray], values: Mapping[str, float],
                   ) -> np.ndarray:
    """Replicates of the average over sets (resample within every set, then average), over
    the sets whose point value is defined; a replicate is NaN if any of them is NaN there."""
    names = [n for n in per_set if math.isfinite(values.get(n, math.nan))]
    if not names:
        size = len(next(iter(per_set.values()))) if per_set else 0
        return np.full(size, np.nan)
    return np.mean(np.stack([per_set[n] for n in names]), axis=0)

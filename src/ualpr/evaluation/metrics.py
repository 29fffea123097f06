"""Place-recognition and uncertainty metrics, in percent (0-100), as the paper defines them.

Conventions (REFERENCE.md, "Metrics"): `correct` is 1 for a correct prediction and 0 for an error;
`uncertainty` U is higher when the method is less sure, so -U is a confidence score that should rank
correct predictions first. Every curve is computed exactly and tie-aware in O(N log N) from one sort
of U: queries with equal U form a *tie group* that is always treated as a whole (or, where a curve
cuts a group, as the expected value over a uniformly random order inside the group), so results
never depend on the order of the input rows.

Undefined values are `float('nan')`, never an exception: AuROC and FPR@95%TPR need both correct and
wrong predictions, AuPR needs at least one correct prediction, and every metric needs at least one
query. Invalid input (not 1-D, lengths differ, labels not 0/1, non-finite U) raises `ValueError`.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike

__all__ = [
    "ErrorRejectionCurve",
    "auer",
    "aupr",
    "auroc",
    "error_rejection_curve",
    "error_type_split",
    "expected_calibration_error",
    "fpr_at_95tpr",
    "recall_at_k",
    "recall_at_one_percent",
    "recall_at_one_percent_k",
    "uncertainty_metrics",
]


# ----------------------------------------------------------------------------- input and tie groups
def _as_labels(values: ArrayLike, name: str) -> np.ndarray:
    arr = np.asarray(values)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be 1-D, got shape {arr.shape}")
    if arr.dtype != bool:
        if arr.size and not np.isin(arr, (0, 1)).all():
            raise ValueError(f"{name} must hold only 0/1 or booleans")
        arr = arr.astype(bool)
    return arr


def _validate(correct: ArrayLike, uncertainty: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    c = _as_labels(correct, "correct")
    u = np.asarray(uncertainty, dtype=np.float64)
    if u.ndim != 1:
        raise ValueError(f"uncertainty must be 1-D, got shape {u.shape}")
    if c.shape != u.shape:
        raise ValueError(f"correct has {c.size} values but uncertainty has {u.size}")
    if not np.isfinite(u).all():
        raise ValueError(
            f"uncertainty holds {int((~np.isfinite(u)).sum())} non-finite value(s) (NaN or inf)"
        )
    return c, u


class _Groups(NamedTuple):
    """Tie groups of U in ascending order (most certain first), as cumulative counts.

    `count[g]` and `errors[g]` are the numbers of queries and of errors in groups 0..g; `value[g]`
    is the group's U. Cumulative integer counts keep every curve exact.
    """

    value: np.ndarray
    count: np.ndarray
    errors: np.ndarray

    @property
    def n(self) -> int:
        return int(self.count[-1]) if self.count.size else 0

    @property
    def num_errors(self) -> int:
        return int(self.errors[-1]) if self.errors.size else 0

    @property
    def num_correct(self) -> int:
        return self.n - self.num_errors

    @property
    def correct(self) -> np.ndarray:
        return self.count - self.errors


def _groups(correct: np.ndarray, uncertainty: np.ndarray) -> _Groups:
    order = np.argsort(uncertainty, kind="stable")
    u = uncertainty[order]
    err = (~correct[order]).astype(np.int64)
    ends = np.flatnonzero(np.diff(u)) + 1 if u.size else np.empty(0, np.int64)
    ends = np.append(ends, u.size) if u.size else ends
    cum_err = np.cumsum(err)
    return _Groups(u[ends - 1], ends.astype(np.int64), cum_err[ends - 1])


# --------------------------------------------------------------------------------- ranking metrics
def auroc(correct: ArrayLike, uncertainty: ArrayLike) -> float:
    """Area under the ROC curve of telling correct from wrong predictions by -U, in %.

    The probability that a random correct prediction has lower U than a random error, ties
    counted 1/2 (the Mann-Whitney U statistic), which is exactly
    `100 * sklearn.metrics.roc_auc_score(correct, -uncertainty)`. 50 is chance, 100 is perfect.
    NaN when all predictions are correct or all are wrong (the ROC curve is undefined).
    """
    return _auroc(_groups(*_validate(correct, uncertainty)))


def _auroc(g: _Groups) -> float:
    pos, neg = g.num_correct, g.num_errors
    if pos == 0 or neg == 0:
        return float("nan")
    pos_g = np.diff(g.correct, prepend=0)
    neg_g = np.diff(g.errors, prepend=0)
    # Each correct query beats every error in a later (more uncertain) group and half-beats ties.
    wins = pos_g * (neg - g.errors) * 2 + pos_g * neg_g
    return float(100.0 * wins.sum() / (2.0 * pos * neg))


def aupr(correct: ArrayLike, uncertainty: ArrayLike) -> float:
    """Area under the precision-recall curve for detecting CORRECT predictions by -U, in %.

    Step-wise average precision, AP = sum_n (R_n - R_{n-1}) P_n over the distinct thresholds (tie
    groups) in order of increasing U, exactly `100 * sklearn.metrics.average_precision_score(
    correct, -uncertainty)`. Its chance level is the fraction correct (Recall@1), so read it next
    to that. 100 when every prediction is correct; NaN when none is.
    """
    return _aupr(_groups(*_validate(correct, uncertainty)))


def _aupr(g: _Groups) -> float:
    if g.num_correct == 0:
        return float("nan")
    tp = g.correct
    precision = tp / g.count
    recall_step = np.diff(tp, prepend=0) / g.num_correct
    return float(100.0 * np.sum(recall_step * precision))


def fpr_at_95tpr(correct: ArrayLike, uncertainty: ArrayLike, target_tpr: float = 0.95) -> float:
    """FPR at 95% TPR, in %: how many errors are still accepted when 95% of correct ones are.

    Accept the queries with U <= lambda for the smallest lambda at which
    TPR = |U_C <= lambda| / |U_C| reaches `target_tpr`; return FPR = |U_I <= lambda| / |U_I| (the
    standard FPR: the paper's printed FPR equation is the error rate). Same as taking, in
    sklearn's `roc_curve(correct, -U, drop_intermediate=False)` (the default drops the
    collinear thresholds that the search may land on),
    `fpr[np.searchsorted(tpr, target_tpr, side="left")]`.
    Lower is better. NaN when all predictions are correct or all are wrong.
    """
    return _fpr_at_tpr(_groups(*_validate(correct, uncertainty)), target_tpr)


def _fpr_at_tpr(g: _Groups, target_tpr: float) -> float:
    if not 0.0 <= target_tpr <= 1.0:
        raise ValueError(f"target_tpr must be in [0, 1], got {target_tpr}")
    pos, neg = g.num_correct, g.num_errors
    if pos == 0 or neg == 0:
        return float("nan")
    tpr = g.correct / pos
    first = int(np.argmax(tpr >= target_tpr))  # tpr reaches 1.0 in the last group
    return float(100.0 * g.errors[first] / neg)


# --------------------------------------------------------------------------- error vs rejection
class ErrorRejectionCurve(NamedTuple):
    """Error rate of the kept queries against the fraction rejected, both as fractions in [0, 1]."""

    rejection: np.ndarray
    error_rate: np.ndarray


def _segment_coefficients(g: _Groups) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Expected errors among the K most certain queries, errors(K) = a_g + b_g K on group g.

    Keeping K (real) queries keeps every group that ends at or before K and, of the group that the
    boundary cuts, the fraction that fits: its expected error count under a uniformly random order
    inside the group is linear in K with slope b_g = (errors in g) / (size of g).
    """
    start = np.concatenate(([0], g.count[:-1]))
    err_start = np.concatenate(([0], g.errors[:-1]))
    slope = (g.errors - err_start) / (g.count - start)
    intercept = err_start - start * slope
    return start, err_start, slope, intercept


def error_rejection_curve(
    correct: ArrayLike,
    uncertainty: ArrayLike,
    rejection: ArrayLike | None = None,
) -> ErrorRejectionCurve:
    """The exact, tie-aware error vs rejection (sparsification) curve.

    Rejecting the most uncertain fraction r of the N queries keeps K = N (1 - r) queries (K real);
    the error rate is E(r) = errors(K) / K with errors(K) the expected number of errors among the
    kept queries when the rejection boundary cuts a tie group at random (see
    `_segment_coefficients`). At r = 1 nothing is kept; E(1) is defined as the limit K -> 0, the
    error fraction of the most certain tie group (so a method sure of its errors is penalised up
    to the end). Within a tie group errors(K) is linear but E is a + b / K-shaped, not linear in r.

    With `rejection=None` returns the curve at the tie-group boundaries (r = 1 - count/N, plus
    r = 1), in increasing r; for no ties that is every integer K, the usual sparsification plot.
    Given an array of rejection fractions in [0, 1], returns the exact curve at those values (a
    common grid for averaging or plotting several methods).
    """
    g = _groups(*_validate(correct, uncertainty))
    n = g.n
    if n == 0:
        empty = np.empty(0)
        return ErrorRejectionCurve(empty, empty)
    start, err_start, slope, _ = _segment_coefficients(g)
    if rejection is None:
        kept = np.concatenate((g.count[::-1], [0])).astype(np.float64)
        errors = np.concatenate((g.errors[::-1], [0])).astype(np.float64)
        rate = np.where(kept > 0, errors / np.maximum(kept, 1), slope[0])
        return ErrorRejectionCurve(1.0 - kept / n, rate)
    r = np.asarray(rejection, dtype=np.float64)
    if r.size and (not np.isfinite(r).all() or r.min() < 0 or r.max() > 1):
        raise ValueError("rejection fractions must lie in [0, 1]")
    kept = n * (1.0 - r)
    seg = np.clip(np.searchsorted(g.count, kept, side="left"), 0, g.count.size - 1)
    errors = err_start[seg] + (kept - start[seg]) * slope[seg]
    rate = np.where(kept > 0, errors / np.where(kept > 0, kept, 1.0), slope[0])
    return ErrorRejectionCurve(r, rate)


def auer(
    correct: ArrayLike,
    uncertainty: ArrayLike,
    variant: Literal["exact", "released"] = "exact",
) -> float:
    """Area under the error vs rejection curve over r in [0, 1], in %; lower is better.

    `variant="exact"` (the default) integrates `error_rejection_curve` exactly: with
    K = N (1 - r), AuER = (1/N) int_0^N errors(K)/K dK, and on tie group g (K from s_g to e_g)
    errors(K) = a_g + b_g K, so each group contributes b_g (e_g - s_g) + a_g ln(e_g / s_g) (the
    first group has a = 0).
    All ties in U give the plain error rate (the value of a random ranking); a perfect ranking of
    a fraction eps of errors gives eps + (1 - eps) ln(1 - eps), about eps^2 / 2, not 0.

    `variant="released"` reproduces the paper's released code: thresholds at the percentiles
    `np.percentile(U, q)` for q = 100, 99, ..., 0 (linear interpolation), keep the queries with
    U <= threshold, error rate among them (never empty: the 0th percentile is min U), rejection =
    1 - kept / N, trapezoid rule over those 101 points. It only approximates the exact area: chords
    over 1% steps of U's quantiles (coarser where ties merge quantiles), and the slice of r beyond
    the minimum-U group is left out (it never reaches r = 1).
    NaN for no queries.
    """
    c, u = _validate(correct, uncertainty)
    if variant == "released":
        return _auer_released(_groups(c, u), u)
    if variant != "exact":
        raise ValueError(f"unknown AuER variant {variant!r}: use 'exact' or 'released'")
    return _auer_exact(_groups(c, u))


def _auer_exact(g: _Groups) -> float:
    if g.n == 0:
        return float("nan")
    start, _, slope, intercept = _segment_coefficients(g)
    log_term = np.zeros(g.count.size)
    later = start > 0
    log_term[later] = intercept[later] * np.log1p((g.count[later] - start[later]) / start[later])
    area = g.num_errors + log_term.sum()  # sum_g b_g (e_g - s_g) is the total error count
    return float(100.0 * area / g.n)


def _auer_released(g: _Groups, uncertainty: np.ndarray) -> float:
    if g.n == 0:
        return float("nan")
    thresholds = np.percentile(uncertainty, np.arange(100, -1, -1))
    # Keeping U <= threshold keeps whole tie groups: the last group whose value <= threshold.
    last = np.searchsorted(g.value, thresholds, side="right") - 1  # >= 0: thresholds >= min U
    kept, errors = g.count[last], g.errors[last]
    error = errors / kept
    rejection = 1.0 - kept / g.n
    return float(100.0 * np.sum(np.diff(rejection) * (error[1:] + error[:-1]) / 2.0))


# ------------------------------------------------------------------------------------------ recall
def recall_at_k(first_correct_rank: ArrayLike, ks: Iterable[int] | int) -> dict[int, float]:
    """Recall@K in % for each K: the share of queries whose first correct retrieval ranks < K.

    `first_correct_rank` is the 0-based rank of the first correct database entry in each query's
    retrieved list, -1 if none is correct (or none retrieved). The caller averages per
    database/query pairing where the protocol says so (cross-run). NaN for no queries.
    """
    rank = np.asarray(first_correct_rank)
    if rank.ndim != 1:
        raise ValueError(f"first_correct_rank must be 1-D, got shape {rank.shape}")
    if rank.size and (not np.issubdtype(rank.dtype, np.integer) or rank.min() < -1):
        raise ValueError("first_correct_rank must hold integer ranks >= 0, or -1 for no match")
    ks = [ks] if isinstance(ks, (int, np.integer)) else list(ks)
    out: dict[int, float] = {}
    for k in ks:
        if int(k) < 1:
            raise ValueError(f"K must be >= 1, got {k}")
        hit = (rank >= 0) & (rank < int(k))
        out[int(k)] = float(100.0 * hit.mean()) if rank.size else float("nan")
    return out


def recall_at_one_percent(first_correct_rank: ArrayLike, num_database: ArrayLike) -> float:
    """Recall@1% in %: the share of queries whose first correct retrieval ranks below the K of
    their own database, max(round(num_database / 100), 1) (in-session, every query has its
    own database; cross-run, a pair's queries share one). NaN for no queries."""
    rank = np.asarray(first_correct_rank)
    size = np.asarray(num_database)
    if rank.shape != size.shape or rank.ndim != 1:
        raise ValueError("first_correct_rank and num_database must be 1-D of one length")
    if rank.size == 0:
        return float("nan")
    sizes, row = np.unique(size, return_inverse=True)
    k = np.array([recall_at_one_percent_k(int(n)) for n in sizes], np.int64)[row.reshape(-1)]
    return float(100.0 * ((rank >= 0) & (rank < k)).mean())


def recall_at_one_percent_k(num_database: int) -> int:
    """The K of Recall@1%: max(round(num_database / 100), 1), with Python's round (half to even),
    as the released code does (e.g. 250 entries -> K = 2, 350 -> K = 4)."""
    if num_database < 0:
        raise ValueError(f"num_database must be >= 0, got {num_database}")
    return max(round(num_database / 100), 1)


# ---------------------------------------------------------------------------- summaries and splits
def uncertainty_metrics(correct: ArrayLike, uncertainty: ArrayLike) -> dict[str, float]:
    """AuROC, AuER (exact and released), AuPR and FPR@95%TPR of one set of predictions, in %."""
    c, u = _validate(correct, uncertainty)
    g = _groups(c, u)  # one sort shared by all
    return {
        "auroc": _auroc(g),
        "auer": _auer_exact(g),
        "auer_released": _auer_released(g, u),
        "aupr": _aupr(g),
        "fpr_at_95tpr": _fpr_at_tpr(g, 0.95),
    }


def error_type_split(
    correct: ArrayLike, has_true_match: ArrayLike, uncertainty: ArrayLike
) -> dict[str, float | int]:
    """AuROC and AuER of each error type against the correct predictions (paper Table II).

    'Incorrect match' errors: a true match exists but the top-1 is wrong. 'No match' errors: the
    query has no true match in the database (always an error; the ideal U is high). Each type is
    scored on the correct predictions plus that type's errors only. NaN for a type with no
    errors; counts are returned alongside. A correct query without a true match is a
    contradiction and raises ValueError.
    """
    c, u = _validate(correct, uncertainty)
    m = _as_labels(has_true_match, "has_true_match")
    if m.shape != c.shape:
        raise ValueError(f"has_true_match has {m.size} values but correct has {c.size}")
    if (c & ~m).any():
        raise ValueError(f"{int((c & ~m).sum())} queries are marked correct but have no true match")
    out: dict[str, float | int] = {
        "num_correct": int(c.sum()),
        "num_incorrect_match": int((~c & m).sum()),
        "num_no_match": int((~m).sum()),
    }
    for name, errors in (("incorrect_match", ~c & m), ("no_match", ~m)):
        keep = c | errors
        present = bool(errors.any())
        out[f"auroc_{name}"] = auroc(c[keep], u[keep]) if present else float("nan")
        out[f"auer_{name}"] = auer(c[keep], u[keep]) if present else float("nan")
    return out


DIRECTIONS = ("same_direction", "reverse")


def direction_split(
    correct: ArrayLike, has_true_match: ArrayLike, heading_change_deg: ArrayLike,
    uncertainty: ArrayLike, reverse_deg: float = 90.0,
) -> dict[str, float | int]:
    """R@1 and AuROC (%) of the revisit queries driven the same way as the place's nearest
    earlier scan (heading change <= `reverse_deg`) and of those driven in reverse, each over
    that group's revisits alone (AuROC: telling its correct top-1s from its wrong ones). Empty
    where no revisit has a heading; NaN for an empty group (AuROC also for a one-class one)."""
    c, u = _validate(correct, uncertainty)
    m = _as_labels(has_true_match, "has_true_match")
    h = np.asarray(heading_change_deg, np.float64).reshape(-1)
    if m.shape != c.shape or h.shape != c.shape:
        raise ValueError("correct, has_true_match and heading_change_deg must have equal length")
    known = m & np.isfinite(h)
    if not known.any():
        return {}
    out: dict[str, float | int] = {}
    for name, rows in zip(DIRECTIONS, (known & (h <= reverse_deg), known & (h > reverse_deg)),
                          strict=True):
        out[f"num_{name}"] = int(rows.sum())
        out[f"recall@1_{name}"] = float(100.0 * c[rows].mean()) if rows.any() else float("nan")
        out[f"auroc_{name}"] = auroc(c[rows], u[rows])
    return out


def expected_calibration_error(correct: ArrayLike, p_correct: ArrayLike, bins: int = 15) -> float:
    """Expected calibration error (%) of probabilities of being correct, over `bins` equal-mass
    bins: sum_b (n_b / N) |mean(correct_b) - mean(p_b)|, the queries sorted by p (stable; bins
    of equal size up to one query, as `np.array_split` cuts them). Only for methods whose
    uncertainty is a probability; NaN without queries."""
    c, p = _validate(correct, p_correct)
    if bins < 1:
        raise ValueError(f"bins must be >= 1, got {bins}")
    if ((p < 0) | (p > 1)).any():
        raise ValueError("p_correct must lie in [0, 1]")
    if c.size == 0:
        return float("nan")
    order = np.argsort(p, kind="stable")
    total = 0.0
    for part in np.array_split(order, min(bins, c.size)):
        total += len(part) * abs(float(c[part].mean()) - float(p[part].mean()))
    return 100.0 * total / c.size


def calibrated_ece_band(p_correct: ArrayLike, bins: int = 15, draws: int = 1000,
                        level: float = 0.95, seed: int = 0) -> tuple[float, float]:
    """The central `level` band (%) of the ECE that a perfectly calibrated model with these
    same predictions scores: labels drawn as Bernoulli(p), `draws` times.

    ECE is biased upwards on finite sets (every bin's mean is noisy), so a calibrated model
    scores several points on a few hundred queries; an ECE means "miscalibrated" only above
    this band. The bins are those of `expected_calibration_error` (the sort by p does not
    depend on the labels), so the simulation is one matrix product."""
    p = np.asarray(p_correct, np.float64).reshape(-1)
    if ((p < 0) | (p > 1)).any() or not np.isfinite(p).all():
        raise ValueError("p_correct must lie in [0, 1]")
    if p.size == 0:
        return float("nan"), float("nan")
    order = np.argsort(p, kind="stable")
    parts = np.array_split(order, min(bins, p.size))
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), p.size]))
    ece = np.zeros(draws)
    chunk = max(1, (1 << 22) // p.size)  # draws at a time: a few MB of labels
    for start in range(0, draws, chunk):
        labels = rng.random((min(chunk, draws - start), p.size)) < p
        for part in parts:
            ece[start:start + len(labels)] += len(part) * np.abs(
                labels[:, part].mean(axis=1) - p[part].mean())
    ece *= 100.0 / p.size
    tail = 50.0 * (1.0 - level)
    lo, hi = np.percentile(ece, [tail, 100.0 - tail])
    return float(lo), float(hi)


def reliability_bins(correct: ArrayLike, p_correct: ArrayLike, bins: int = 15,
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The reliability diagram of `expected_calibration_error`'s equal-mass bins: per bin the
    mean predicted P(correct), the observed share correct, and the number of queries."""
    c, p = _validate(correct, p_correct)
    if c.size == 0:
        empty = np.zeros(0)
        return empty, empty, empty.astype(np.int64)
    order = np.argsort(p, kind="stable")
    parts = np.array_split(order, min(bins, c.size))
    return (np.array([p[part].mean() for part in parts]),
            np.array([c[part].mean() for part in parts]),
            np.array([len(part) for part in parts], np.int64))


# --------------------------------------------------------------------------------- loop closures
class ClosureCurve(NamedTuple):
    """Accepting the closures of U <= each distinct U (most certain first): how many were
    accepted, how many of those were right, and the recall (right accepted / the queries with a
    true match, the closures there were to find), in %; `precision` likewise."""

    threshold: np.ndarray
    accepted: np.ndarray
    right: np.ndarray
    recall: np.ndarray
    precision: np.ndarray


def closure_curve(correct: ArrayLike, has_true_match: ArrayLike,
                  uncertainty: ArrayLike) -> ClosureCurve:
    """The precision-recall curve of loop-closure detection: a closure is accepted when its U
    is at most the threshold (ties accepted together), right when its top-1 is correct; the
    recall's denominator is every query with a true match, accepted or not, so a method that
    finds few closures cannot score a high recall by being sure of them."""
    c, u = _validate(correct, uncertainty)
    m = _as_labels(has_true_match, "has_true_match")
    if m.shape != c.shape:
        raise ValueError(f"has_true_match {m.shape} and correct {c.shape} differ in shape")
    if (c & ~m).any():
        raise ValueError("a correct top-1 needs a true match")
    g = _groups(c, u)
    matches = int(m.sum())
    with np.errstate(divide="ignore", invalid="ignore"):
        recall = 100.0 * g.correct / matches if matches else np.full(len(g.count), np.nan)
        precision = 100.0 * g.correct / g.count
    return ClosureCurve(g.value, g.count, g.correct, recall, precision)


def recall_at_precision(correct: ArrayLike, has_true_match: ArrayLike, uncertainty: ArrayLike,
                        target: float = 100.0) -> float:
    """The largest recall (%) of any threshold whose accepted closures are at least `target`%
    right; at 100 (the default, what a robot's map needs): the recall at which every accepted
    closure is right, 0 if the most certain closure is already wrong. NaN without a query that
    has a true match."""
    curve = closure_curve(correct, has_true_match, uncertainty)
    if not len(curve.recall) or np.isnan(curve.recall).all():
        return float("nan")
    ok = curve.precision >= target - 1e-9
    return float(curve.recall[ok].max()) if ok.any() else 0.0


def max_f1(correct: ArrayLike, has_true_match: ArrayLike, uncertainty: ArrayLike) -> float:
    """The best F1 (%) of closure precision and recall over every threshold (NaN without a
    query that has a true match)."""
    curve = closure_curve(correct, has_true_match, uncertainty)
    if not len(curve.recall) or np.isnan(curve.recall).all():
        return float("nan")
    p, r = curve.precision, curve.recall
    with np.errstate(divide="ignore", invalid="ignore"):
        f1 = np.where(p + r > 0, 2 * p * r / (p + r), 0.0)
    return float(f1.max())


def closure_ap(correct: ArrayLike, has_true_match: ArrayLike, uncertainty: ArrayLike) -> float:
    """Area under the closure precision-recall curve (%), step-wise: the sum over thresholds of
    the recall gained times the precision there (average precision, with the recall of closure
    detection: a curve that stops short of 100% recall leaves its remaining area out)."""
    curve = closure_curve(correct, has_true_match, uncertainty)
    if not len(curve.recall) or np.isnan(curve.recall).all():
        return float("nan")
    gained = np.diff(curve.recall, prepend=0.0)
    return float(np.sum(gained * curve.precision) / 100.0)


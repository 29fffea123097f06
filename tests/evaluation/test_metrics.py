"""Metrics against sklearn, brute-force integration and hand-computed values."""

from __future__ import annotations

import itertools
import math
import time

import numpy as np
import pytest
from sklearn.metrics import average_precision_score, roc_auc_score, roc_curve

from ualpr.evaluation.metrics import (
    auer,
    aupr,
    auroc,
    error_rejection_curve,
    error_type_split,
    fpr_at_95tpr,
    recall_at_k,
    recall_at_one_percent_k,
    uncertainty_metrics,
)


def _data(n: int, seed: int, ties: bool) -> tuple[np.ndarray, np.ndarray]:
    """Correctness that depends on U (so metrics are far from 50%), with or without ties."""
    rng = np.random.default_rng(seed)
    u = rng.normal(size=n)
    correct = rng.random(n) < 1 / (1 + np.exp(2 * u))
    if ties:
        u = np.round(u * 2) / 2  # a handful of distinct values
    return correct, u


CASES = [(n, seed, ties) for n in (7, 50, 500) for seed in (0, 1) for ties in (False, True)]


# ------------------------------------------------------------------------------ sklearn references
@pytest.mark.parametrize("n,seed,ties", CASES)
def test_auroc_aupr_match_sklearn(n: int, seed: int, ties: bool) -> None:
    correct, u = _data(n, seed, ties)
    if correct.all() or not correct.any():
        pytest.skip("degenerate draw")
    assert auroc(correct, u) == pytest.approx(100 * roc_auc_score(correct, -u), abs=1e-9)
    assert aupr(correct, u) == pytest.approx(100 * average_precision_score(correct, -u), abs=1e-9)


@pytest.mark.parametrize("n,seed,ties", CASES)
def test_fpr_at_95tpr_matches_roc_curve(n: int, seed: int, ties: bool) -> None:
    correct, u = _data(n, seed, ties)
    if correct.all() or not correct.any():
        pytest.skip("degenerate draw")
    fpr, tpr, _ = roc_curve(correct, -u, drop_intermediate=False)
    expected = 100 * fpr[np.searchsorted(tpr, 0.95, side="left")]
    assert fpr_at_95tpr(correct, u) == pytest.approx(expected, abs=1e-9)


def test_ranking_metrics_hand_values_and_degenerate() -> None:
    # correct U: 0, 1(tie with an error), errors U: 1, 2 -> pairs: (0<1)1 (0<2)1 (1=1).5 (1<2)1
    correct, u = np.array([1, 1, 0, 0]), np.array([0.0, 1.0, 1.0, 2.0])
    assert auroc(correct, u) == pytest.approx(100 * 3.5 / 4)
    assert auroc(correct, -u) == pytest.approx(100 * 0.5 / 4)
    assert math.isnan(auroc([1, 1], [0.0, 1.0]))
    assert math.isnan(auroc([0, 0], [0.0, 1.0]))
    assert math.isnan(fpr_at_95tpr([1, 1], [0.0, 1.0]))
    assert aupr([1, 1], [0.0, 1.0]) == 100.0
    assert math.isnan(aupr([0, 0], [0.0, 1.0]))
    assert math.isnan(auroc([], []))
    # Row order must not matter, even inside tie groups.
    correct, u = _data(200, 3, ties=True)
    perm = np.random.default_rng(0).permutation(200)
    for f in (auroc, aupr, fpr_at_95tpr, auer):
        assert f(correct[perm], u[perm]) == pytest.approx(f(correct, u), abs=1e-12)


# ------------------------------------------------------------------------------------------ AuER
def _dense_auer_no_ties(correct: np.ndarray, u: np.ndarray, points: int = 200_001) -> float:
    """Brute force: E(r) = errors(K)/K with K = N(1-r) and errors linear between integer K."""
    order = np.argsort(u)
    cum = np.concatenate(([0.0], np.cumsum(~correct[order])))
    n = len(u)
    r = np.linspace(0.0, 1.0, points)
    kept = n * (1 - r)
    errors = np.interp(kept, np.arange(n + 1), cum)
    rate = np.where(kept > 0, errors / np.maximum(kept, 1e-300), float(~correct[order][0]))
    return 100 * float(np.sum(np.diff(r) * (rate[1:] + rate[:-1]) / 2))


@pytest.mark.parametrize("n,seed", [(5, 0), (40, 1), (40, 2), (300, 3)])
def test_auer_exact_matches_dense_integration_without_ties(n: int, seed: int) -> None:
    correct, u = _data(n, seed, ties=False)
    assert auer(correct, u) == pytest.approx(_dense_auer_no_ties(correct, u), abs=1e-3)


def test_auer_exact_with_ties_is_mean_over_all_tie_orders() -> None:
    u = np.array([0, 0, 0, 1, 1, 2, 2, 2], dtype=float)
    correct = np.array([1, 0, 1, 1, 0, 0, 1, 0], dtype=bool)
    groups = [np.flatnonzero(u == v) for v in np.unique(u)]
    areas = []
    for orders in itertools.product(*(itertools.permutations(g) for g in groups)):
        broken = u.copy()
        for order in orders:
            broken[list(order)] += np.arange(len(order)) * 1e-3
        areas.append(auer(correct, broken))
    assert len(areas) == 6 * 2 * 6
    assert auer(correct, u) == pytest.approx(np.mean(areas), abs=1e-10)
    # The dense brute force agrees on one of the tie-broken orders too.
    assert areas[-1] == pytest.approx(_dense_auer_no_ties(correct, broken), abs=1e-3)


def test_auer_hand_computed_and_limits() -> None:
    # K in [0,1]: no errors; K in [1,2]: (K-1)/K -> (1/2) int_1^2 (1 - 1/K) dK = (1 - ln 2)/2.
    assert auer([1, 0], [0.0, 1.0]) == pytest.approx(100 * (1 - math.log(2)) / 2)
    # Reversed: K in [0,1]: 1; K in [1,2]: 1/K -> (1 + ln 2)/2.
    assert auer([1, 0], [1.0, 0.0]) == pytest.approx(100 * (1 + math.log(2)) / 2)
    # All tied: the error rate at every r.
    assert auer([1, 0, 0, 1, 1], [3.0] * 5) == pytest.approx(40.0)
    assert auer([1, 1, 1], [0.0, 1.0, 2.0]) == 0.0
    assert auer([0, 0], [0.0, 1.0]) == 100.0
    # Perfect ranking of a fraction eps of errors: eps + (1 - eps) ln(1 - eps).
    n, eps = 1000, 0.07
    correct = np.arange(n) >= int(eps * n)
    u = -np.arange(n, dtype=float)  # errors (first indices) get the highest U
    assert auer(correct, u) == pytest.approx(100 * (eps + (1 - eps) * math.log(1 - eps)))
    # Inverted: errors(K) = min(K, eps N) -> eps (1 - ln eps).
    assert auer(correct, -u) == pytest.approx(100 * eps * (1 - math.log(eps)))
    assert math.isnan(auer([], []))


def _released_loop(correct: np.ndarray, u: np.ndarray) -> float:
    rejection, error = [], []
    for q in range(100, -1, -1):
        thr = np.percentile(u, q)
        kept = u <= thr
        error.append((~correct[kept]).mean())
        rejection.append(1 - kept.mean())
    return 100 * float(np.trapezoid(error, rejection))


@pytest.mark.parametrize("n,seed,ties", CASES)
def test_auer_released_matches_loop(n: int, seed: int, ties: bool) -> None:
    correct, u = _data(n, seed, ties)
    assert auer(correct, u, variant="released") == pytest.approx(
        _released_loop(correct, u), abs=1e-9
    )
    if n >= 500:  # the two variants estimate the same area
        assert auer(correct, u, variant="released") == pytest.approx(auer(correct, u), abs=1.5)


def test_error_rejection_curve_breakpoints_and_grid() -> None:
    u = np.array([0.0, 1.0, 1.0, 2.0])
    correct = np.array([0, 1, 0, 1], dtype=bool)
    curve = error_rejection_curve(correct, u)
    np.testing.assert_allclose(curve.rejection, [0.0, 0.25, 0.75, 1.0])
    # kept 4: 2/4, kept 3: 2/3, kept 1: 1/1; r = 1: limit = error share of the most certain group
    np.testing.assert_allclose(curve.error_rate, [0.5, 2 / 3, 1.0, 1.0])
    grid = error_rejection_curve(correct, u, rejection=[0.0, 0.5, 0.25, 0.875, 1.0])
    # r = 0.5 keeps K = 2 of which group {1,1} contributes 1 query with 0.5 expected errors
    np.testing.assert_allclose(grid.error_rate, [0.5, 1.5 / 2, 2 / 3, 1.0, 1.0])
    # The exact integral equals a dense integral of the grid evaluation.
    correct, u = _data(60, 5, ties=True)
    r = np.linspace(0, 1, 200_001)
    rate = error_rejection_curve(correct, u, rejection=r).error_rate
    dense = 100 * np.sum(np.diff(r) * (rate[1:] + rate[:-1]) / 2)
    assert auer(correct, u) == pytest.approx(dense, abs=1e-3)
    with pytest.raises(ValueError, match="rejection"):
        error_rejection_curve(correct, u, rejection=[1.5])


# ---------------------------------------------------------------------------------- recall, split
def test_recall_at_k() -> None:
    rank = np.array([0, 0, 1, 3, -1, 24, -1, 2])
    out = recall_at_k(rank, [1, 2, 4, 25])
    assert out == {1: 25.0, 2: 37.5, 4: 62.5, 25: 75.0}
    assert recall_at_k(rank, 1) == {1: 25.0}
    assert math.isnan(recall_at_k(np.array([], dtype=int), [1])[1])
    with pytest.raises(ValueError):
        recall_at_k(rank, [0])
    with pytest.raises(ValueError):
        recall_at_k(np.array([0.5]), [1])


def test_recall_at_one_percent_k_uses_bankers_rounding() -> None:
    assert recall_at_one_percent_k(9492) == 95
    assert recall_at_one_percent_k(250) == 2
    assert recall_at_one_percent_k(350) == 4
    assert recall_at_one_percent_k(149) == 1
    assert recall_at_one_percent_k(40) == 1
    assert recall_at_one_percent_k(0) == 1


def test_error_type_split() -> None:
    rng = np.random.default_rng(0)
    n = 300
    has_match = rng.random(n) < 0.7
    correct = has_match & (rng.random(n) < 0.8)
    u = rng.normal(size=n) + 2.0 * ~has_match + 1.0 * (~correct & has_match)
    out = error_type_split(correct, has_match, u)
    im = correct | (has_match & ~correct)
    assert out["num_correct"] == correct.sum()
    assert out["num_incorrect_match"] == (has_match & ~correct).sum()
    assert out["num_no_match"] == (~has_match).sum()
    assert out["auroc_incorrect_match"] == pytest.approx(auroc(correct[im], u[im]))
    assert out["auer_incorrect_match"] == pytest.approx(auer(correct[im], u[im]))
    nm = correct | ~has_match
    assert out["auroc_no_match"] == pytest.approx(auroc(correct[nm], u[nm]))
    assert out["auer_no_match"] == pytest.approx(auer(correct[nm], u[nm]))
    assert out["auroc_no_match"] > out["auroc_incorrect_match"] > 50  # no-match U is shifted more
    cross_run = error_type_split(correct[has_match], has_match[has_match], u[has_match])
    assert math.isnan(cross_run["auroc_no_match"]) and math.isnan(cross_run["auer_no_match"])
    assert cross_run["num_no_match"] == 0
    with pytest.raises(ValueError, match="no true match"):
        error_type_split([1], [0], [0.0])


# ----------------------------------------------------------------------------- validation, speed
@pytest.mark.parametrize(
    "correct,u,match",
    [
        ([1, 0], [0.0], "values"),
        ([[1, 0]], [[0.0, 1.0]], "1-D"),
        ([1, 0], [0.0, np.nan], "non-finite"),
        ([1, 0], [0.0, np.inf], "non-finite"),
        ([1, 2], [0.0, 1.0], "0/1"),
    ],
)
def test_invalid_input_raises(correct: list, u: list, match: str) -> None:
    for f in (auroc, aupr, fpr_at_95tpr, auer, error_rejection_curve):
        with pytest.raises(ValueError, match=match):
            f(correct, u)


def test_all_metrics_on_60k_are_fast() -> None:
    correct, u = _data(60_000, 0, ties=False)
    uncertainty_metrics(correct, u)  # warm up
    start = time.perf_counter()
    out = uncertainty_metrics(correct, u)
    elapsed = time.perf_counter() - start
    assert all(np.isfinite(v) for v in out.values())
    assert elapsed < 0.5, f"{elapsed * 1000:.0f} ms"  # ~20 ms measured; generous for shared CPUs


def test_expected_calibration_error_against_a_loop_over_equal_mass_bins() -> None:
    from ualpr.evaluation.metrics import expected_calibration_error

    rng = np.random.default_rng(3)
    p = rng.uniform(size=103)
    c = rng.uniform(size=103) < p ** 2
    order = sorted(range(103), key=lambda i: p[i])
    sizes = [7] * 13 + [6] * 2  # 103 = 13 * 7 + 2 * 6, the larger bins first
    total, start = 0.0, 0
    for size in sizes:
        rows = order[start:start + size]
        start += size
        total += size * abs(np.mean([c[i] for i in rows]) - np.mean([p[i] for i in rows]))
    assert expected_calibration_error(c, p) == pytest.approx(100 * total / 103, rel=1e-12)
    # perfectly calibrated bins, and a maximally wrong forecaster
    assert expected_calibration_error([1, 0, 1, 0], [0.5] * 4, bins=1) == 0.0
    assert expected_calibration_error([1, 1, 0, 0], [0.0, 0.0, 1.0, 1.0], bins=2) == 100.0
    assert np.isnan(expected_calibration_error([], []))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        expected_calibration_error([1], [1.5])


def test_the_calibrated_ece_band_is_where_a_calibrated_model_scores() -> None:
    """Labels drawn from the predictions themselves (a calibrated model) score inside the band
    about 95% of the time; the band is well above 0 on a few hundred queries (ECE's bias);
    a confidently wrong model scores far above it."""
    from ualpr.evaluation.metrics import (
        calibrated_ece_band,
        expected_calibration_error,
        reliability_bins,
    )

    rng = np.random.default_rng(0)
    p = rng.beta(4, 2, 300)
    lo, hi = calibrated_ece_band(p)
    assert 0 < lo < hi < 20
    inside = [lo <= expected_calibration_error(rng.random(300) < p, p) <= hi
              for _ in range(200)]
    assert 0.88 < np.mean(inside) <= 1.0
    overconfident = np.clip(p + 0.3, 0, 1)
    assert expected_calibration_error(rng.random(300) < p, overconfident) > hi
    assert calibrated_ece_band(p) == (lo, hi)  # seeded
    mean_p, share, counts = reliability_bins(rng.random(300) < p, p)
    assert counts.sum() == 300 and len(counts) == 15
    assert np.all(np.diff(mean_p) >= 0) and np.all((share >= 0) & (share <= 1))


@pytest.mark.parametrize("seed,ties", [(0, False), (1, True), (2, True), (3, False)])
def test_closure_metrics_against_a_brute_force_sweep(seed: int, ties: bool) -> None:
    """Recall at 100% precision, recall at 95%, max F1 and AP of loop-closure detection, by
    sweeping every threshold: accept U <= t; recall over the queries with a true match."""
    from ualpr.evaluation.metrics import closure_ap, max_f1, recall_at_precision

    rng = np.random.default_rng(seed)
    n = 120
    has = rng.random(n) < 0.7
    correct = has & (rng.random(n) < 0.75)
    u = rng.normal(size=n) - 1.5 * correct
    if ties:
        u = np.round(u, 1)
    u[np.argmin(u)] -= 1.0  # the most certain closure: right or wrong by the draw
    best = {100.0: 0.0, 95.0: 0.0}
    f1, ap, last_recall = 0.0, 0.0, 0.0
    for t in np.unique(u):
        accepted = u <= t
        right = int((accepted & correct).sum())
        precision = 100.0 * right / accepted.sum()
        recall = 100.0 * right / has.sum()
        for target in best:
            if precision >= target:
                best[target] = max(best[target], recall)
        if precision + recall > 0:
            f1 = max(f1, 2 * precision * recall / (precision + recall))
        ap += (recall - last_recall) * precision / 100.0
        last_recall = recall
    assert recall_at_precision(correct, has, u) == pytest.approx(best[100.0], abs=1e-9)
    assert recall_at_precision(correct, has, u, 95.0) == pytest.approx(best[95.0], abs=1e-9)
    assert max_f1(correct, has, u) == pytest.approx(f1, abs=1e-9)
    assert closure_ap(correct, has, u) == pytest.approx(ap, abs=1e-9)


def test_recall_at_full_precision_is_zero_when_the_surest_closure_is_wrong() -> None:
    from ualpr.evaluation.metrics import recall_at_precision

    correct = np.array([False, True, True, True])
    has = np.ones(4, bool)
    assert recall_at_precision(correct, has, np.array([0.0, 1.0, 2.0, 3.0])) == 0.0
    assert recall_at_precision(correct, has, np.array([3.0, 1.0, 2.0, 0.5])) == 75.0
    # a tie between a right and a wrong closure is accepted together: not 100% precise
    assert recall_at_precision(correct, has, np.array([1.0, 1.0, 2.0, 3.0])) == 0.0
    with pytest.raises(ValueError, match="true match"):
        recall_at_precision(np.array([True]), np.array([False]), np.array([0.0]))

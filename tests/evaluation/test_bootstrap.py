"""Bootstrap intervals against independent computations: the materialised resample, DeLong's
analytic variance of AuROC, and a brute-force paired permutation test."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ualpr.errors import DataFormatError, UalprError
from ualpr.evaluation import metrics
from ualpr.evaluation.bootstrap import (
    BootstrapOptions,
    Resampler,
    difference_interval,
    mean_over_sets,
    percentile_interval,
    pool_seeds,
    replicates,
    resampling_units,
    summary_intervals,
    weighted_recall_at_1,
    weighted_uncertainty_metrics,
)
from ualpr.evaluation.protocols import summarize
from ualpr.evaluation.table import QueryTable, error_types


def _table(rng: np.random.Generator, *, insession: bool = False, n_queries: int = 40,
           runs: int = 3, ties: bool = False, name: str = "toy") -> QueryTable:
    """A per-query table of a cross-run set (every query against every other run) or an
    in-session run (one row per scan, 1 s apart, a third without a true match)."""
    if insession:
        n = n_queries
        has = rng.random(n) > 0.33
        cols = dict(db_run=np.zeros(n, np.int64), query_run=np.full(n, -1),
                    query_index=np.arange(n), query_time_s=1000.0 + np.arange(n) * 1.0)
    else:
        qr, qi, dr = [], [], []
        for n_run in range(runs):
            for i in range(n_queries // runs):
                for m in range(runs):
                    if m != n_run:
                        qr.append(n_run), qi.append(i), dr.append(m)
        n = len(qr)
        has = np.ones(n, bool)
        cols = dict(db_run=np.array(dr), query_run=np.array(qr), query_index=np.array(qi),
                    query_time_s=np.full(n, np.nan))
    u = rng.normal(size=n)
    if ties:
        u = np.round(u * 2) / 2
    correct = has & (rng.random(n) < 1 / (1 + np.exp(2 * u)))
    rank = np.where(correct, 0, np.where(has & (rng.random(n) < 0.5), 3, -1))
    return QueryTable(
        set_name=np.full(n, name), protocol=np.full(n, "insession" if insession else "cross_run"),
        num_database=np.full(n, 50), top1_index=np.zeros(n, np.int64),
        query_path=np.array([f"q{i}" for i in range(n)]), top1_path=np.full(n, "d"),
        top1_distance_m=np.zeros(n), correct=correct, has_true_match=has,
        first_correct_rank=rank, uncertainty=u, uncertainty_similarity=-np.tanh(u + 0.3),
        error_type=error_types(correct, has), query_descriptor_l1=np.ones(n), **cols)


def _materialise(table: QueryTable, weights: np.ndarray) -> QueryTable:
    return table.select(np.repeat(np.arange(len(table)), weights.astype(np.int64)))


@pytest.mark.parametrize("insession", [False, True])
@pytest.mark.parametrize("ties", [False, True])
def test_replicates_equal_metrics_of_the_materialised_resample(insession, ties):
    rng = np.random.default_rng(3)
    table = _table(rng, insession=insession, ties=ties, n_queries=60)
    resampler = Resampler(table, BootstrapOptions(resamples=12, seed=4, block_s=5.0))
    reps = replicates(table, resampler)
    for b, weights in enumerate(next(resampler.weights())):
        resample = _materialise(table, weights)
        expected = summarize(resample)
        for key in ("recall@1", "auroc", "auer", "auroc_similarity", "auer_similarity",
                    "auroc_no_match", "auer_incorrect_match", "recall@100%precision",
                    "recall@100%precision_similarity"):
            want = expected[key]
            if math.isnan(want):
                assert math.isnan(reps[key][b]), key
            else:
                assert reps[key][b] == pytest.approx(want, abs=1e-9), (key, b)


def test_weighted_metrics_match_the_metric_functions_on_repeated_rows():
    rng = np.random.default_rng(0)
    correct = rng.random(200) < 0.7
    u = np.round(rng.normal(size=200), 1)  # many ties
    w = rng.integers(0, 4, size=(5, 200)).astype(float)
    got = weighted_uncertainty_metrics(correct, u, w)
    for b in range(5):
        rows = np.repeat(np.arange(200), w[b].astype(int))
        assert got["auroc"][b] == pytest.approx(metrics.auroc(correct[rows], u[rows]), abs=1e-9)
        assert got["auer"][b] == pytest.approx(metrics.auer(correct[rows], u[rows]), abs=1e-9)
    # a resample without errors: AuROC undefined, AuER zero
    only_correct = np.where(correct, 1.0, 0.0)[None]
    out = weighted_uncertainty_metrics(correct, u, only_correct)
    assert math.isnan(out["auroc"][0]) and out["auer"][0] == 0.0


def test_recall_is_averaged_over_the_pairs_present():
    rng = np.random.default_rng(1)
    table = _table(rng, runs=3, n_queries=30)
    w = np.ones((1, len(table)))
    assert weighted_recall_at_1(table, w)[0] == pytest.approx(summarize(table)["recall@1"])
    w[0, table.pair_ids() == 0] = 0  # a pair left out entirely is not averaged in
    assert weighted_recall_at_1(table, w)[0] == pytest.approx(
        summarize(table.select(table.pair_ids() != 0))["recall@1"])


def test_units_are_query_submaps_cross_run_and_time_blocks_in_session():
    rng = np.random.default_rng(2)
    cross = _table(rng, runs=3, n_queries=9)
    units = resampling_units(cross)
    # one unit per (query run, query index), holding both of its database-run rows
    assert len(np.unique(units)) == 9
    for u in np.unique(units):
        rows = units == u
        assert rows.sum() == 2 and len(set(cross.query_index[rows])) == 1
    ins = _table(rng, insession=True, n_queries=95)  # 1 s apart: 30 s blocks of 30 scans
    units = resampling_units(ins, block_s=30.0)
    np.testing.assert_array_equal(np.bincount(units), [30, 30, 30, 5])
    assert (np.diff(units) >= 0).all()  # contiguous in time
    old = ins.select(np.arange(len(ins)))
    old.query_time_s[:] = np.nan  # a table written before query times were recorded
    with pytest.raises(DataFormatError, match="query_time_s"):
        resampling_units(old)


def test_resamples_are_paired_and_reproducible_per_set():
    rng = np.random.default_rng(5)
    a = _table(rng, n_queries=30)
    options = BootstrapOptions(resamples=50, seed=9)
    r1, r2 = Resampler(a, options), Resampler(a, options)
    np.testing.assert_array_equal(r1.counts, r2.counts)
    # another method's table of the same rows, in another order, is aligned to the reference
    shuffled = a.select(rng.permutation(len(a)))
    np.testing.assert_allclose(replicates(shuffled, r1)["auroc"], replicates(a, r1)["auroc"])
    # another set (name) gets other resamples
    other = Resampler(_table(np.random.default_rng(5), n_queries=30, name="other"), options)
    assert not np.array_equal(other.counts, r1.counts)
    with pytest.raises(DataFormatError, match="rows"):
        replicates(a.select(np.arange(len(a) - 1)), r1)


def _delong_se(correct: np.ndarray, u: np.ndarray) -> float:
    """DeLong et al. (1988): the variance of the AuROC from its structural components."""
    x, y = -u[correct], -u[~correct]  # confidence of correct / wrong predictions
    psi = (x[:, None] > y[None, :]) + 0.5 * (x[:, None] == y[None, :])
    v10, v01 = psi.mean(axis=1), psi.mean(axis=0)
    return 100 * math.sqrt(v10.var(ddof=1) / len(x) + v01.var(ddof=1) / len(y))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_bootstrap_standard_error_of_auroc_matches_delong(seed):
    rng = np.random.default_rng(seed)
    n = 400
    u = rng.normal(size=n)
    correct = rng.random(n) < 1 / (1 + np.exp(1.5 * u))
    w = rng.multinomial(n, np.full(n, 1 / n), size=4000).astype(float)
    se = weighted_uncertainty_metrics(correct, u, w)["auroc"].std(ddof=1)
    assert se == pytest.approx(_delong_se(correct, u), rel=0.08)


def _brute_force_auroc(correct: np.ndarray, u: np.ndarray) -> float:
    x, y = u[correct], u[~correct]
    return 100 * float(((x[:, None] < y[None, :]) + 0.5 * (x[:, None] == y[None, :])).mean())


def _permutation_p(correct_a, u_a, correct_b, u_b, rounds: int, rng) -> float:
    """Paired permutation test of AuROC_a - AuROC_b: each query's two predictions swapped at
    random (exchangeable under the null), every statistic recomputed from scratch."""
    observed = _brute_force_auroc(correct_a, u_a) - _brute_force_auroc(correct_b, u_b)
    extreme = 0
    for _ in range(rounds):
        swap = rng.random(len(u_a)) < 0.5
        ca, cb = np.where(swap, correct_b, correct_a), np.where(swap, correct_a, correct_b)
        ua, ub = np.where(swap, u_b, u_a), np.where(swap, u_a, u_b)
        d = _brute_force_auroc(ca, ua) - _brute_force_auroc(cb, ub)
        extreme += abs(d) >= abs(observed) - 1e-12
    return extreme / rounds


@pytest.mark.parametrize("effect,seed", [(0.0, 0), (0.0, 1), (0.5, 0), (0.5, 2), (1.0, 1)])
def test_paired_difference_agrees_with_a_permutation_test(effect, seed):
    rng = np.random.default_rng(seed)
    n = 60
    correct = rng.random(n) < 0.6
    shared = rng.normal(size=n) - 0.8 * correct  # the methods share most of their signal
    u_a = shared + rng.normal(0, 0.6, n) - effect * correct
    u_b = shared + rng.normal(0, 0.6, n)
    cols = dict(set_name=np.full(n, "s"), protocol=np.full(n, "cross_run"),
                db_run=np.zeros(n, np.int64), query_run=np.ones(n, np.int64),
                query_index=np.arange(n), query_path=np.full(n, "q"),
                num_database=np.full(n, 10), top1_index=np.zeros(n, np.int64),
                top1_path=np.full(n, "d"), top1_distance_m=np.zeros(n), correct=correct,
                has_true_match=np.ones(n, bool), first_correct_rank=np.where(correct, 0, -1),
                error_type=error_types(correct, np.ones(n, bool)))
    a = QueryTable(**cols, uncertainty=u_a, uncertainty_similarity=u_a)
    b = QueryTable(**cols, uncertainty=u_b, uncertainty_similarity=u_b)
    resampler = Resampler(a, BootstrapOptions(resamples=4000, seed=seed))
    diff = replicates(a, resampler)["auroc"] - replicates(b, resampler)["auroc"]
    p_bootstrap = 2 * min((diff <= 0).mean(), (diff >= 0).mean())
    p_permutation = _permutation_p(correct, u_a, correct, u_b, 3000, np.random.default_rng(7))
    assert p_bootstrap == pytest.approx(p_permutation, abs=0.05)
    lo, hi = difference_interval(replicates(a, resampler)["auroc"],
                                 replicates(b, resampler)["auroc"])
    if abs(p_permutation - 0.05) > 0.01:  # away from the threshold both tests decide alike
        assert (lo > 0 or hi < 0) == (p_permutation < 0.05)


def test_percentile_interval_and_undefined_replicates():
    values = np.arange(1001, dtype=float)
    assert percentile_interval(values) == pytest.approx((25.0, 975.0))
    mostly_nan = np.r_[np.full(100, np.nan), np.arange(900.0)]
    assert all(math.isnan(v) for v in percentile_interval(mostly_nan))
    assert all(math.isnan(v) for v in percentile_interval(np.zeros(0)))
    with pytest.raises(ValueError, match="shape"):
        difference_interval(np.zeros(3), np.zeros(4))


def test_pooled_seeds_widen_the_interval_by_the_seed_spread():
    rng = np.random.default_rng(0)
    base = rng.normal(70, 1.0, 2000)  # one seed's query-resample replicates
    same = pool_seeds([base, base, base])
    np.testing.assert_allclose(same, base)  # identical seeds: no extra variation
    shifted = pool_seeds([base - 4, base, base + 4])
    assert shifted.mean() == pytest.approx(base.mean(), abs=0.3)
    width = np.subtract(*percentile_interval(shifted)[::-1])
    assert width > np.subtract(*percentile_interval(base)[::-1]) + 3


def test_mean_over_sets_uses_the_sets_with_a_defined_value():
    per_set = {"a": np.array([1.0, 2.0]), "b": np.array([3.0, np.nan]), "c": np.array([9., 9.])}
    out = mean_over_sets(per_set, {"a": 1.5, "b": 3.0, "c": math.nan})
    assert out[0] == 2.0 and math.isnan(out[1])


def test_summary_intervals_hold_the_point_estimates():
    rng = np.random.default_rng(11)
    table = _table(rng, insession=True, n_queries=300)
    point = summarize(table)
    ci = summary_intervals(table, BootstrapOptions(resamples=300))
    for key in ("recall@1", "auroc", "auer", "auroc_similarity"):
        lo, hi = ci[f"{key}_ci"]
        assert lo <= point[key] <= hi, key
    assert ci["bootstrap_units"] == 10 and ci["bootstrap_block_s"] == 30.0
    assert summary_intervals(table, BootstrapOptions(resamples=0)) == {}
    with pytest.raises(UalprError, match="block"):
        BootstrapOptions(block_s=0)
    with pytest.raises(UalprError, match="bootstrap"):
        BootstrapOptions(resamples=-1)

"""The calibrated threshold: its bound, its guarantee on held-out data, edge cases, the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.stats import binom

from ualpr.calibration import (
    CorrectnessCurve,
    calibrate_threshold,
    candidate_counts,
    clopper_pearson_upper,
    evaluate_threshold,
    fit_correctness,
    min_accepted,
)
from ualpr.cli import main
from ualpr.errors import UalprError
from ualpr.evaluation.table import QueryTable

# The known model: U ~ Uniform(0, 1), P(wrong | U = u) = 0.2 u^2, so the error rate among the
# queries with U <= lam is 0.2 lam^2 / 3, and precision 0.99 holds exactly for lam <= LAM_STAR.
LAM_STAR = float(np.sqrt(0.01 * 3 / 0.2))


def draw(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    u = rng.uniform(0, 1, n)
    return rng.uniform(0, 1, n) >= 0.2 * u**2, u


def true_error(lam: float) -> float:
    lam = min(lam, 1.0)
    return 0.2 * lam**2 / 3


def test_clopper_pearson_is_the_binomial_tail() -> None:
    for k, n in [(0, 10), (3, 50), (20, 200)]:
        p = float(clopper_pearson_upper(k, n, 0.1))
        assert binom.cdf(k, n, p) == pytest.approx(0.1, rel=1e-6)
    assert float(clopper_pearson_upper(0, 20, 0.1)) == pytest.approx(1 - 0.1 ** (1 / 20))
    assert float(clopper_pearson_upper(5, 5, 0.1)) == 1.0
    n = min_accepted(0.99, 0.1)
    assert n == 230 and clopper_pearson_upper(0, n, 0.1) <= 0.01 < clopper_pearson_upper(
        0, n - 1, 0.1)


def test_guarantee_holds_on_held_out_data_over_seeds() -> None:
    """In >= 1 - delta of the seeds the true precision at the threshold reaches the target, and
    the held-out precision is >= target minus 3 binomial standard deviations (the tolerance for
    estimating it from a finite held-out split)."""
    target, delta, seeds = 0.99, 0.1, 40
    ok_true, ok_held, feasible, reach = 0, 0, 0, []
    for seed in range(seeds):
        rng = np.random.default_rng(seed)
        cal = calibrate_threshold(*draw(8000, rng), target, delta)
        correct, u = draw(20000, rng)
        if not cal.feasible:  # accepts nothing: precision is not violated
            ok_true += 1
            ok_held += 1
            continue
        feasible += 1
        assert cal.error_bound <= 1 - target and cal.precision >= target
        ok_true += 1 - true_error(cal.threshold) >= target
        precision, _, accepted = evaluate_threshold(correct, u, cal.threshold)
        ok_held += precision >= target - 3 * np.sqrt(target * (1 - target) / accepted)
        reach.append(cal.threshold / LAM_STAR)
    assert ok_true >= (1 - delta) * seeds
    assert ok_held >= (1 - delta) * seeds
    # not vacuous: nearly always a threshold, accepting a good share of what the truth allows
    assert feasible >= 0.9 * seeds and np.mean(reach) > 0.6


def test_the_naive_threshold_would_fail_the_guarantee() -> None:
    """Guards the test above: the largest threshold with calibration precision >= target breaks
    the truth in far more than delta of the seeds, so a code that did that would be caught."""
    bad = 0
    for seed in range(40):
        correct, u = draw(4000, np.random.default_rng(seed))
        order = np.argsort(u)
        prec = np.cumsum(correct[order]) / np.arange(1, len(u) + 1)
        ok = np.flatnonzero(prec >= 0.99)
        bad += true_error(u[order][ok[-1]]) > 0.01
    assert bad > 0.1 * 40


def test_threshold_is_the_last_passing_candidate_of_the_scan() -> None:
    u = np.arange(1000, dtype=float)
    correct = np.ones(1000, bool)
    correct[[400, 600, 601, 602, 603, 604, 605, 606]] = False
    cal = calibrate_threshold(correct, u, 0.99, 0.1)
    counts = candidate_counts(1000, min_accepted(0.99, 0.1))
    assert counts[0] == 230 and counts[-1] == 1000
    assert all(b / a < 1.1 + 1e-2 for a, b in zip(counts[:-2], counts[1:-1], strict=True))
    last = None  # brute force: the scan over the counts, stopping at the first failing bound
    for c in counts:
        if clopper_pearson_upper((~correct[:c]).sum(), c, 0.1) > 0.01:
            break
        last = c
    assert 400 < last < 1000
    assert cal.threshold == u[last - 1]
    assert cal.num_accepted == last
    assert cal.precision == pytest.approx(correct[:last].mean())
    assert cal.coverage == pytest.approx(last / 1000)
    assert cal.accept(np.array([u[last - 1], u[last - 1] + 0.5])).tolist() == [True, False]


def test_ties_are_accepted_together() -> None:
    u = np.repeat(np.arange(10.0), 100)
    correct = np.ones(1000, bool)
    correct[950] = False  # one error in the last tie block
    cal = calibrate_threshold(correct, u, 0.99, 0.1)
    assert cal.num_accepted % 100 == 0
    assert cal.num_accepted == int((u <= cal.threshold).sum())


def test_infeasible_accepts_nothing() -> None:
    rng = np.random.default_rng(0)
    too_few = calibrate_threshold(np.ones(100, bool), rng.uniform(size=100), 0.99, 0.1)
    assert not too_few.feasible and too_few.accept(np.zeros(3)).tolist() == [False] * 3
    confidently_wrong = np.ones(1000, bool)
    confidently_wrong[:5] = False
    cal = calibrate_threshold(confidently_wrong, np.arange(1000.0), 0.99, 0.1)
    assert not cal.feasible and cal.num_accepted == 0
    everything = calibrate_threshold(np.ones(500, bool), rng.uniform(size=500), 0.99, 0.1)
    assert everything.coverage == 1.0
    with pytest.raises(UalprError, match="target"):
        calibrate_threshold(np.ones(5, bool), np.zeros(5), 1.0)
    with pytest.raises(UalprError, match="NaN"):
        calibrate_threshold(np.ones(2, bool), np.array([0.0, np.nan]))


def _table(correct: np.ndarray, u: np.ndarray, u_sim: np.ndarray) -> QueryTable:
    n = len(u)
    return QueryTable(
        set_name=np.full(n, "s"), protocol=np.full(n, "insession"), db_run=np.zeros(n),
        query_run=np.full(n, -1), query_index=np.arange(n), query_path=np.full(n, "q"),
        num_database=np.full(n, 100), top1_index=np.zeros(n), top1_path=np.full(n, "d"),
        top1_distance_m=np.zeros(n), correct=correct, has_true_match=np.ones(n, bool),
        first_correct_rank=np.where(correct, 0, -1), uncertainty=u, uncertainty_similarity=u_sim,
        error_type=np.where(correct, "correct", "incorrect_match"))


def test_cli_writes_threshold_json(tmp_path, capsys) -> None:
    rng = np.random.default_rng(5)
    correct, u = draw(3000, rng)
    run = tmp_path / "results" / "set"
    run.mkdir(parents=True)
    _table(correct, u, rng.uniform(size=3000)).to_csv(run / "queries.csv")
    (run / "config.json").write_text(json.dumps({"arguments": {"method": "standard+spread"}}))
    out = tmp_path / "cal"
    assert main(["calibrate", str(run / "queries.csv"), "--target", "0.99", "--out",
                 str(out)]) == 0
    record = json.loads((out / "threshold.json").read_text())
    want = calibrate_threshold(correct, u, 0.99, 0.1)
    assert record["threshold"] == pytest.approx(want.threshold)
    assert record["method"] == "standard+spread" and record["score"] == "native"
    assert record["num_queries"] == 3000 and record["delta"] == 0.1
    assert record["precision"] >= 0.99 and 0 < record["coverage"] <= 1
    curve = CorrectnessCurve.from_dict(record["p_correct"])
    assert curve.num_queries == 3000
    np.testing.assert_allclose(curve(u), fit_correctness(correct, u)(u))
    assert "threshold" in capsys.readouterr().out
    # --score similarity uses the other column: random, so no threshold reaches 99.9%
    code = main(["calibrate", str(run), "--score", "similarity", "--target", "0.999",
                 "--out", str(tmp_path / "sim")])
    assert code == 2 and not (tmp_path / "sim" / "threshold.json").exists()
    assert "no threshold" in capsys.readouterr().err


def test_cli_holdout_reports_held_out_precision(tmp_path) -> None:
    rng = np.random.default_rng(6)
    correct, u = draw(4000, rng)
    _table(correct, u, u).to_csv(tmp_path / "queries.csv")
    assert main(["calibrate", str(tmp_path / "queries.csv"), "--holdout", "0.5", "--target",
                 "0.95", "--out", str(tmp_path / "o")]) == 0
    record = json.loads((tmp_path / "o" / "threshold.json").read_text())
    assert record["num_queries"] == 2000
    assert record["holdout"]["num_queries"] == 2000
    assert record["target_precision"] == 0.95
    assert record["holdout"]["precision"] >= 0.94


@pytest.mark.parametrize("seed", range(6))
def test_p_correct_is_sklearns_isotonic_regression(seed: int) -> None:
    from sklearn.isotonic import IsotonicRegression

    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 400))
    u = np.round(rng.normal(size=n), 1 if seed % 2 else 8)  # with and without ties
    correct = rng.random(n) < 1 / (1 + np.exp(3 * u))
    curve = fit_correctness(correct, u)
    want = IsotonicRegression(increasing=False, out_of_bounds="clip").fit(u, correct * 1.0)
    x = np.linspace(-5, 5, 801)
    np.testing.assert_allclose(curve(x), want.predict(x), atol=1e-12)
    assert np.all(np.diff(curve(x)) <= 1e-12)  # more uncertain is never more likely right
    again = CorrectnessCurve.from_dict(json.loads(json.dumps(curve.to_dict())))
    np.testing.assert_array_equal(again(x), curve(x))


def test_p_correct_refuses_what_is_not_a_curve() -> None:
    with pytest.raises(UalprError, match="no calibration queries"):
        fit_correctness(np.zeros(0, bool), np.zeros(0))
    for bad in ({"knots": [0, 1], "values": [0.2, 0.8]}, {"knots": [1, 0], "values": [1, 0]},
                {"knots": [0], "values": [1.5]}, {"knots": "x"}, []):
        with pytest.raises(UalprError, match="correctness curve"):
            CorrectnessCurve.from_dict(bad)

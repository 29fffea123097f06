"""A rejection threshold with a distribution-free precision guarantee, from held-out queries.

A robot closing loops needs "accept a match when U <= lambda" with lambda chosen so that, say,
99% of accepted matches are right: a wrong loop closure can wreck a map, a rejected right one
costs little. Picking lambda where the calibration precision first drops below 99% overfits the
calibration set: about half the time the deployed precision would be lower.

`calibrate_threshold` controls the risk instead (Learn-then-Test, Angelopoulos et al. 2021,
with fixed-sequence testing and exact binomial tests). With alpha = 1 - target:

1. Candidate thresholds: the calibration uncertainty of rank c_j (accepting the c_j most certain
   queries, and any tied with the last), for accepted counts growing geometrically,
   c_j = ceil(n_min step^j) up to all n queries (step 1.1), where n_min =
   `min_accepted(target, delta)` is the fewest accepted queries with which zero errors can pass.
2. At each candidate, in increasing order, the Clopper-Pearson upper (1 - delta) confidence
   bound of the error rate among the accepted calibration queries is computed (exact for a
   binomial count). The scan moves on while the bound is <= alpha and stops at the first
   candidate that fails; the threshold is the last that passed.

Stopping at the first failure is what makes testing many thresholds cost nothing in delta: the
family-wise error is that of one test (fixed-sequence testing), where a Bonferroni correction
would test each at delta / G. The geometric grid keeps the scan from stopping on noise: tested
at every rank, one early error among the few most certain queries would end it (the bound with
1 error needs 389 accepted queries for 99%); tested at c_j, that error is diluted by the next
step. The grid depends on n only, never on the labels.

**Guarantee.** If calibration and deployment queries are exchangeable (drawn i.i.d. from the same
distribution of (uncertainty, correct): same environment, sensor, method and map conditions), then
with probability at least 1 - delta over the calibration set the error rate among accepted
queries at the threshold is at most 1 - target. Precisely: the candidates are the calibration
scores at fixed ranks, so given the scores the test sequence is fixed; the accepted queries'
errors are then independent Bernoullis, whose sum is no more spread than a binomial of the same
mean (Hoeffding 1956), so each test is valid for their mean error rate, which tends to the
population rate at the threshold as the calibration set grows. Nothing is claimed under a shift
of distribution (a new environment): calibrate on data like the deployment's.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from scipy.stats import beta

from ualpr.errors import UalprError

__all__ = ["Calibration", "CorrectnessCurve", "calibrate_threshold", "candidate_counts",
           "clopper_pearson_upper", "fit_correctness",
           "evaluate_threshold", "min_accepted"]

BOUND = "clopper-pearson, fixed-sequence (learn-then-test)"
GRID_STEP = 1.1


def clopper_pearson_upper(errors: np.ndarray | int, n: np.ndarray | int, delta: float,
                          ) -> np.ndarray:
    """Upper (1 - delta) Clopper-Pearson bound of a binomial rate from `errors` out of `n`.

    The largest p with P(Binomial(n, p) <= errors) >= delta; 1 where errors == n or n == 0.
    """
    errors = np.asarray(errors, np.float64)
    n = np.asarray(n, np.float64)
    full = (errors >= n) | (n <= 0)
    a = errors + 1.0
    b = np.where(full, 1.0, n - errors)
    return np.where(full, 1.0, beta.ppf(1.0 - delta, a, b))


def min_accepted(target_precision: float, delta: float) -> int:
    """The fewest accepted queries with which zero errors pass: ceil(log delta / log target)."""
    _check_levels(target_precision, delta)
    n = math.ceil(math.log(delta) / math.log(target_precision) - 1e-12)
    while clopper_pearson_upper(0, n, delta) > 1.0 - target_precision:  # rounding guard
        n += 1
    return n


@dataclass(frozen=True)
class Calibration:
    """A calibrated rejection rule: accept a prediction when its uncertainty <= `threshold`.

    `threshold` None: no threshold reaches the target on this calibration data, and the rule
    accepts nothing. `precision` and `coverage` (fraction accepted) are on the calibration data;
    `error_bound` is the upper confidence bound of the error rate at the threshold.
    """

    threshold: float | None
    target_precision: float
    delta: float
    num_queries: int
    num_accepted: int
    precision: float
    coverage: float
    error_bound: float
    bound: str = BOUND

    @property
    def feasible(self) -> bool:
        return self.threshold is not None

    def accept(self, uncertainty: np.ndarray | float) -> np.ndarray:
        """Which predictions to accept (all False when infeasible)."""
        u = np.asarray(uncertainty, np.float64)
        if self.threshold is None:
            return np.zeros(u.shape, bool)
        return u <= self.threshold

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> Calibration:
        known = {f for f in cls.__dataclass_fields__}
        return cls(**{k: v for k, v in values.items() if k in known})


def _check_levels(target_precision: float, delta: float) -> None:
    if not 0.0 < target_precision < 1.0:
        raise UalprError(f"target precision must be in (0, 1), got {target_precision}")
    if not 0.0 < delta < 1.0:
        raise UalprError(f"delta must be in (0, 1), got {delta}")


def _check(correct: np.ndarray, uncertainty: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c = np.asarray(correct).astype(bool).reshape(-1)
    u = np.asarray(uncertainty, np.float64).reshape(-1)
    if c.shape != u.shape:
        raise UalprError(f"{len(c)} correctness labels but {len(u)} uncertainties")
    if not np.isfinite(u).all():
        raise UalprError(f"{int((~np.isfinite(u)).sum())} uncertainties are NaN or infinite")
    return c, u


def evaluate_threshold(correct: np.ndarray, uncertainty: np.ndarray, threshold: float | None,
                       ) -> tuple[float, float, int]:
    """(precision, coverage, number accepted) of the rule U <= threshold; precision NaN when
    nothing is accepted."""
    c, u = _check(correct, uncertainty)
    accepted = np.zeros(len(u), bool) if threshold is None else u <= threshold
    n = int(accepted.sum())
    precision = float(c[accepted].mean()) if n else float("nan")
    return precision, (n / len(u) if len(u) else 0.0), n


def calibrate_threshold(
    correct: np.ndarray, uncertainty: np.ndarray, target_precision: float = 0.99,
    delta: float = 0.1, step: float = GRID_STEP,
) -> Calibration:
    """The largest threshold of the scan whose accepted queries' error rate is certified
    <= 1 - target at confidence 1 - delta (see the module docstring); `threshold=None` if none."""
    _check_levels(target_precision, delta)
    if step <= 1.0:
        raise UalprError(f"the grid step must be > 1, got {step}")
    c, u = _check(correct, uncertainty)
    n = len(u)
    alpha = 1.0 - target_precision
    u_sorted = np.sort(u, kind="stable")
    wrong_before = np.concatenate([[0], np.cumsum(~c[np.argsort(u, kind="stable")])])
    chosen: tuple[float, int, int, float] | None = None
    for rank in candidate_counts(n, min_accepted(target_precision, delta), step):
        lam = float(u_sorted[rank - 1])
        accepted = int(np.searchsorted(u_sorted, lam, side="right"))  # ties go together
        errors = int(wrong_before[accepted])
        bound = float(clopper_pearson_upper(errors, accepted, delta))
        if bound > alpha:
            break
        chosen = (lam, accepted, errors, bound)
    if chosen is None:
        return Calibration(None, target_precision, delta, n, 0, float("nan"), 0.0, 1.0)
    lam, accepted, errors, bound = chosen
    return Calibration(
        threshold=lam, target_precision=target_precision, delta=delta, num_queries=n,
        num_accepted=accepted, precision=1.0 - errors / accepted, coverage=accepted / n,
        error_bound=bound,
    )


def candidate_counts(n: int, first: int, step: float = GRID_STEP) -> list[int]:
    """The accepted counts tested, in order: ceil(first step^j) below n, then n (none if
    n < first). A function of n alone, so the test sequence never depends on the labels."""
    if n < first:
        return []
    counts, x = [], float(first)
    while math.ceil(x) < n:
        if not counts or math.ceil(x) > counts[-1]:
            counts.append(math.ceil(x))
        x *= step
    return [*counts, n]


# --------------------------------------------------------------------------- P(correct | U)
@dataclass(frozen=True)
class CorrectnessCurve:
    """P(correct | uncertainty): isotonic regression of correctness on uncertainty (more
    uncertain, never more likely right), fitted on calibration queries by pool-adjacent-
    violators and read by linear interpolation between its knots, clipped at the ends (what
    sklearn's `IsotonicRegression(increasing=False, out_of_bounds="clip")` predicts).

    Unlike the threshold it carries no guarantee: it is the calibration set's frequency of being
    right near a given uncertainty, which a SLAM back end can use as a closure's weight.
    """

    knots: tuple[float, ...]
    values: tuple[float, ...]
    num_queries: int

    def __call__(self, uncertainty: np.ndarray | float) -> np.ndarray:
        return np.interp(np.asarray(uncertainty, np.float64), self.knots, self.values)

    def to_dict(self) -> dict[str, Any]:
        return {"knots": list(self.knots), "values": list(self.values),
                "num_queries": self.num_queries, "fit": "isotonic (decreasing in U)"}

    @classmethod
    def from_dict(cls, values: Any) -> CorrectnessCurve:
        if not isinstance(values, dict):
            raise UalprError("a correctness curve is a JSON object with knots and values")
        try:
            knots = tuple(float(v) for v in values["knots"])
            probs = tuple(float(v) for v in values["values"])
            n = int(values.get("num_queries", 0))
        except (KeyError, TypeError, ValueError) as exc:
            raise UalprError(f"not a correctness curve: {exc}") from None
        ok = (len(knots) == len(probs) >= 1 and np.all(np.isfinite(knots))
              and np.all(np.diff(knots) > 0) and all(0.0 <= p <= 1.0 for p in probs)
              and np.all(np.diff(probs) <= 1e-12))
        if not ok:
            raise UalprError("not a correctness curve: knots must increase and values be "
                             "probabilities that never increase")
        return cls(knots, probs, n)


def fit_correctness(correct: np.ndarray, uncertainty: np.ndarray) -> CorrectnessCurve:
    """The isotonic P(correct | U) of calibration queries (see `CorrectnessCurve`)."""
    c, u = _check(correct, uncertainty)
    if len(u) == 0:
        raise UalprError("no calibration queries to fit P(correct | U) on")
    knots, inverse, counts = np.unique(u, return_inverse=True, return_counts=True)
    sums = np.bincount(inverse.reshape(-1), weights=c.astype(np.float64))
    # pool adjacent violators on a non-increasing fit: blocks of (sum, weight), merged while
    # a block's mean exceeds its predecessor's
    block_sum: list[float] = []
    block_weight: list[float] = []
    block_len: list[int] = []
    for s, w in zip(sums, counts.astype(np.float64)):
        block_sum.append(s)
        block_weight.append(w)
        block_len.append(1)
        while len(block_sum) > 1 and (block_sum[-1] / block_weight[-1]
                                      > block_sum[-2] / block_weight[-2]):
            s2, w2, n2 = block_sum.pop(), block_weight.pop(), block_len.pop()
            block_sum[-1] += s2
            block_weight[-1] += w2
            block_len[-1] += n2
    fitted = np.repeat(np.array(block_sum) / np.array(block_weight), block_len)
    # keep the ends of each constant run only (the same interpolation, fewer knots)
    keep = np.ones(len(knots), bool)
    if len(knots) > 2:
        keep[1:-1] = (fitted[1:-1] != fitted[:-2]) | (fitted[1:-1] != fitted[2:])
    return CorrectnessCurve(tuple(knots[keep].tolist()), tuple(fitted[keep].tolist()), len(u))

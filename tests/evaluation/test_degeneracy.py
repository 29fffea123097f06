"""The degeneracy check flags constant and norm-only uncertainties, and nothing else."""

from __future__ import annotations

import numpy as np

from ualpr.evaluation.degeneracy import check_uncertainty
from ualpr.evaluation.table import QueryTable, error_types


def _table(u: np.ndarray, norm: np.ndarray, similarity: np.ndarray | None = None) -> QueryTable:
    n = len(u)
    correct = np.arange(n) % 3 != 0
    has = np.ones(n, bool)
    return QueryTable(
        set_name=np.full(n, "s"), protocol=np.full(n, "cross_run"), db_run=np.zeros(n, int),
        query_run=np.ones(n, int), query_index=np.arange(n), query_path=np.full(n, "q"),
        num_database=np.full(n, 9), top1_index=np.zeros(n, int), top1_path=np.full(n, "d"),
        top1_distance_m=np.zeros(n), correct=correct, has_true_match=has,
        first_correct_rank=np.where(correct, 0, -1), uncertainty=u,
        uncertainty_similarity=-np.cos(np.arange(n)) if similarity is None else similarity,
        error_type=error_types(correct, has), query_descriptor_l1=norm)


def test_a_function_of_the_norm_is_flagged_a_norm_input_is_not():
    rng = np.random.default_rng(0)
    norm = rng.uniform(5, 10, 300)
    flagged = check_uncertainty(_table(np.exp(-norm), norm))  # monotone, non-linear
    assert flagged.degenerate and flagged.spearman_l1 < -0.99 and "L1 norm" in flagged.reason
    informative = rng.normal(size=300)
    fine = check_uncertainty(_table(0.3 * norm + 3 * informative, norm))  # norm is one input
    assert fine.checked and not fine.degenerate and abs(fine.spearman_l1) < 0.9


def test_a_nearly_constant_uncertainty_is_flagged_whatever_its_offset_or_scale():
    """"Nearly constant" is about ties, not about the spread relative to the mean: an
    informative U plus 1000 (or times 1000) ranks the queries exactly as U does."""
    rng = np.random.default_rng(1)
    norm = rng.uniform(5, 10, 100)
    u = rng.normal(size=100)
    for shifted in (u + 1000.0, 1000.0 * u, 1e-9 * u):
        assert not check_uncertainty(_table(shifted, norm)).degenerate
    out = check_uncertainty(_table(np.full(100, 2.0), norm))
    assert out.degenerate and "constant" in out.reason and out.largest_tie == 1.0
    half = np.where(np.arange(100) < 50, 0.25, u)  # one value holds half of the queries
    assert check_uncertainty(_table(half, norm)).degenerate
    assert not check_uncertainty(_table(np.where(np.arange(100) < 49, 0.25, u), norm)).degenerate


def test_similarity_uncertainties_and_old_tables_are_not_judged():
    rng = np.random.default_rng(2)
    u = rng.normal(size=50)
    assert not check_uncertainty(_table(u, np.ones(50), similarity=u)).checked
    old = check_uncertainty(_table(u, np.full(50, np.nan)))
    assert old.checked and not old.degenerate and old.as_dict()["spearman_l1"] is None

"""Is a method's native uncertainty degenerate? Checked from the per-query table alone.

A method can score well on AuROC for the wrong reason: STUN's variance head, trained briefly on
a student that starts as its teacher, turns into a function of the descriptor's norm. A native
uncertainty is flagged as degenerate on a set when it is

* **nearly constant**: one value (a group of exactly tied values) holds at least half of the
  queries, so at most half can be ranked at all (a test on the spread relative to the mean
  would flag an informative U plus 1000 and pass a constant U times a tiny scale), or
* **a near-monotone function of the L1 norm** of the method's (member-mean) query descriptor:
  |Spearman rank correlation| above 0.9.

Using the norm as one input is fine; only a near-monotone function of it is flagged. Methods
whose native uncertainty is their similarity (identical columns) are not checked.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from scipy.stats import spearmanr

from ualpr.evaluation.table import QueryTable

LARGEST_TIE_SHARE = 0.5
NORM_SPEARMAN = 0.9


@dataclass(frozen=True)
class DegeneracyCheck:
    """The outcome on one set. `checked`: False where the native uncertainty is the similarity
    (nothing to check) or the table has no rows; `largest_tie`: the share of the queries
    holding the most common value of U; `spearman_l1`: NaN where the table has no descriptor
    norms (written before they were recorded) or either column is constant."""

    checked: bool
    degenerate: bool = False
    reason: str = ""
    largest_tie: float = math.nan
    spearman_l1: float = math.nan

    def as_dict(self) -> dict[str, object]:
        return {k: (None if isinstance(v, float) and math.isnan(v) else v)
                for k, v in asdict(self).items()}


def check_uncertainty(table: QueryTable) -> DegeneracyCheck:
    """The degeneracy check of `table`'s native uncertainty (see the module docstring)."""
    u = table.uncertainty
    if len(table) == 0 or np.array_equal(u, table.uncertainty_similarity):
        return DegeneracyCheck(checked=False)
    tie = float(np.unique(u, return_counts=True)[1].max() / len(u))
    if tie >= LARGEST_TIE_SHARE:
        return DegeneracyCheck(True, True, f"nearly constant: one value holds {100 * tie:.0f}% "
                               "of the queries", tie)
    norm = table.query_descriptor_l1
    rho = math.nan
    if np.isfinite(norm).all() and np.ptp(norm) > 0:
        rho = float(spearmanr(u, norm).statistic)
    if math.isfinite(rho) and abs(rho) > NORM_SPEARMAN:
        return DegeneracyCheck(True, True, f"a near-monotone function of the descriptor's L1 norm, "
                               f"Spearman {rho:+.2f}", tie, rho)
    return DegeneracyCheck(True, False, "", tie, rho)

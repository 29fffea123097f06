"""Is a method's native uncertainty degenerate? Checked from the per-query table alone.

A method can score well on AuROC for the wrong reason: STUN's variance head, trained briefly on
a student that starts as its teacher, turns into a function of the descriptor's norm. A native
uncertainty is flagged as degenerate on a set when it is

* **nearly constant**: its standard deviation below 1e-3 of its mean's magnitude, or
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

CONSTANT_RELATIVE_SPREAD = 1e-3
NORM_SPEARMAN = 0.9


@dataclass(frozen=True)
class DegeneracyCheck:
    """The outcome on one set. `checked`: False where the native uncertainty is the similarity
    (nothing to check) or the table has no rows; `spearman_l1`: NaN where the table has no
    descriptor norms (written before they were recorded) or either column is constant."""

    checked: bool
    degenerate: bool = False
    reason: str = ""
    relative_spread: float = math.nan
    spearman_l1: float = math.nan

    def as_dict(self) -> dict[str, object]:
        return {k: (None if isinstance(v, float) and math.isnan(v) else v)
                for k, v in asdict(self).items()}


def check_uncertainty(table: QueryTable) -> DegeneracyCheck:
    """The degeneracy check of `table`'s native uncertainty (see the module docstring)."""
    u = table.uncertainty
    if len(table) == 0 or np.array_equal(u, table.uncertainty_similarity):
        return DegeneracyCheck(checked=False)
    mean = abs(float(np.mean(u)))
    spread = float(np.std(u))
    relative = spread / mean if mean > 0 else (0.0 if spread == 0 else math.inf)
    if spread == 0 or relative < CONSTANT_RELATIVE_SPREAD:
        return DegeneracyCheck(True, True, f"nearly constant (std {relative:.1e} of its mean)",
                               relative)
    norm = table.query_descriptor_l1
    rho = math.nan
    if np.isfinite(norm).all() and np.ptp(norm) > 0:
        rho = float(spearmanr(u, norm).statistic)
    if math.isfinite(rho) and abs(rho) > NORM_SPEARMAN:
        return DegeneracyCheck(True, True, f"a near-monotone function of the descriptor's L1 norm "
                               f"(Spearman {rho:+.2f})", relative, rho)
    return DegeneracyCheck(True, False, "", relative, rho)

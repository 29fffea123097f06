"""The `uncertainty` option of methods whose query has M descriptors (members, passes, heads).

Ensembles, MC Dropout and the one-pass ensembles are all matched by `mean_cosine_match`, so
they offer the same two scores: `"similarity"`, -(mean top-1 cosine similarity over the M), the
paper's choice; or `"variance"`, the variance over the M of that similarity, which needs M >= 2.
The option, its check and the check of M live here once.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from ualpr.errors import ConfigError

Uncertainty = Literal["similarity", "variance"]
UNCERTAINTIES: tuple[str, ...] = ("similarity", "variance")


@dataclass
class AgreementOptions:
    """Base of such a method's `options:` dataclass; subclasses add their own fields."""

    uncertainty: Uncertainty = "similarity"

    def __post_init__(self) -> None:
        if self.uncertainty not in UNCERTAINTIES:
            raise ValueError(f"uncertainty must be 'similarity' or 'variance', "
                             f"got {self.uncertainty!r}")


def checked_uncertainty(method: str, uncertainty: str, count: int | None,
                        what: str = "members") -> str:
    """`uncertainty`, once it is known to be computable from `count` descriptors per query
    (None: not known yet, as for descriptors read from a file)."""
    if uncertainty not in UNCERTAINTIES:
        raise ConfigError(f"{method} uncertainty must be 'similarity' or 'variance', "
                          f"got {uncertainty!r}")
    if uncertainty == "variance" and count is not None and count < 2:
        raise ConfigError(f"{method} uncertainty 'variance' needs at least 2 {what}")
    return uncertainty

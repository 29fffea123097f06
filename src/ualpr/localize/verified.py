"""Verified loop closure: a scan's candidates checked geometrically before one is trusted.

The method's top `k` (and a second method's, e.g. Scan Context's, which finds the reverse
revisits networks miss), plus the time neighbours of the first few (a revisit's best view is
often a scan or two beside the one retrieved), are registered to the query
(`ualpr.verification`); the verified top-1 is the candidate the scans agree on best, its
uncertainty 1 - that agreement, and it comes with the relative pose. Nothing here reads a pose:
the candidates' starting turn is what their method suggests (Scan Context's best shift) or
none; gravity, where the session passes it, serves only to level the scans.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from ualpr.localize.localizer import Candidate, Localization, Localizer
from ualpr.verification import Verification, Verifier, rank


@dataclass
class Verifying:
    """How a loop closure verifies: the `verifier`, how many of the method's candidates it
    checks (`k`), a second source of candidates (`also`, a localizer of another method over the
    same scans) and whether the scans are levelled with the poses' roll and pitch (`gravity`:
    what an IMU gives; the heading is never read)."""

    verifier: Verifier
    k: int = 10
    also: Localizer | None = None
    gravity: bool = True


@dataclass
class VerifiedHit:
    """A scan's verification: the map entries checked (in the order proposed), their
    verifications, the verified top-1 (an index into `entries`, -1: none) and the method's own
    answer before verification."""

    entries: list[int]
    verifications: list[Verification]
    best: int
    proposed: Localization
    seconds: float = 0.0

    @property
    def verification(self) -> Verification | None:
        return self.verifications[self.best] if self.best >= 0 else None


@dataclass(frozen=True)
class Proposal:
    """The candidates to verify, in order, each with its starting turns and its similarity
    under the method that proposed it (NaN: a time neighbour)."""

    entries: list[int]
    yaws: list[list[float]]
    similarity: dict[int, float] = field(default_factory=dict)


def propose(hits: Sequence[Localization], k: int, eligible: int, neighbours_of_top: int,
            span: int) -> Proposal:
    """The first `k` candidates of each hit (the method's, then a second source's), without
    repeats, then the time neighbours (+-`span` map entries, among the `eligible` ones) of the
    first `neighbours_of_top`, which start from their neighbour's turns."""
    entries: list[int] = []
    yaws: dict[int, list[float]] = {}
    similarity: dict[int, float] = {}
    for hit in hits:
        for c in hit.candidates[:k]:
            turns = [0.0] if c.yaw is None else [float(c.yaw)]
            if c.index not in yaws:
                entries.append(c.index)
                yaws[c.index] = turns
                similarity[c.index] = c.similarity
            else:
                yaws[c.index] = sorted(set(yaws[c.index]) | set(turns))
    for j in list(entries[:neighbours_of_top]):
        for d in range(-span, span + 1):
            n = j + d
            if 0 <= n < eligible and n not in yaws:
                entries.append(n)
                yaws[n] = list(yaws[j])
                similarity[n] = math.nan
    return Proposal(entries, [yaws[j] for j in entries], similarity)


def decide(loc: Localizer, proposed: Localization, proposal: Proposal,
           verifications: Sequence[Verification]) -> tuple[Localization, int]:
    """The localisation the verification gives: the candidates re-ranked by score (ties: the
    order proposed), U = 1 - the top-1's score, accepted by the localizer's threshold (which
    must have been calibrated on verified scores), P(correct) from its calibration curve."""
    best = rank(verifications)
    if best < 0:
        return proposed, -1
    order = sorted(range(len(verifications)), key=lambda j: -verifications[j].score)
    xy = loc.positions
    candidates = []
    for j in order:
        e = proposal.entries[j]
        sim = proposal.similarity.get(e, math.nan)
        v = verifications[j]
        candidates.append(Candidate(e, loc.names[e], float(xy[e, 0]), float(xy[e, 1]), sim, -sim,
                                    math.atan2(v.transform[1, 0], v.transform[0, 0])))
    top = candidates[0]
    u = verifications[best].uncertainty
    accepted = loc.threshold is not None and u <= loc.threshold
    p_correct = None if loc.p_correct is None else float(loc.p_correct(u))
    return Localization(index=top.index, path=top.name, northing=top.northing,
                        easting=top.easting, uncertainty=u, similarity=top.similarity,
                        accepted=accepted, threshold=loc.threshold, p_correct=p_correct,
                        candidates=tuple(candidates)), best


def relative_pose_error(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(metres, degrees) of the difference inv(truth) @ estimate of two relative poses."""
    d = np.linalg.inv(truth) @ estimate
    cos = np.clip((np.trace(d[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.linalg.norm(d[:3, 3])), float(math.degrees(math.acos(cos)))

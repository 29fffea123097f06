"""Geometric verification of loop-closure candidates: register each to its query, keep the
relative pose, and turn how well the scans agree into the closure's uncertainty.

Per candidate: a global initial guess from bird's-eye-view images (`ualpr.verification.bev`,
around the yaw the candidate's method suggests, or none), VGICP from it at coarse then fine
voxels (`ualpr.verification.registration`), then the evidence: the share of each scan's points
that the other, aligned, has within `overlap_m` (both ways), the inliers, the residual, the
estimate's translation and yaw, the image correlation's peak and sharpness. The score is the
smaller overlap, and 0 for a candidate that registers farther away than the revisit radius: the
pose says it is another place. Candidates are re-ranked by score (ties: the method's order) and
U = 1 - the verified top-1's score. Nothing is trained or fitted: on the development pair the
smaller overlap separated right from wrong closures best of every feature, and adding the gap
to the second-best place, or agreement between candidates, made it worse (docs/localization.md).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from ualpr.verification.bev import best_guess
from ualpr.verification.geometry import ScanGeometry, scan_geometry
from ualpr.verification.options import VerifyOptions
from ualpr.verification.registration import align, nearest_squared

MIN_POINTS = 30  # fewer fine points than this: nothing to register (an empty or broken scan)
EVIDENCE = ("overlap_query", "overlap_candidate", "inliers", "rmse_m", "translation_m",
            "yaw_deg", "bev_peak", "bev_sharpness", "iterations")


@dataclass(frozen=True)
class Verification:
    """One candidate registered to its query: `transform` = T_query_from_candidate (4, 4) in
    the scans' own frames (p_query = T p_candidate, so pose_candidate = pose_query @ T), its
    `score` in [0, 1] and the evidence, and `information`, the alignment's 6 x 6 Gauss-Newton
    Hessian over a perturbation in the candidate's own frame (rotation first)."""

    transform: np.ndarray
    score: float
    evidence: dict[str, float]
    information: np.ndarray
    seconds: float = 0.0

    @property
    def uncertainty(self) -> float:
        return 1.0 - self.score


NOT_VERIFIED = Verification(np.eye(4), 0.0, dict.fromkeys(EVIDENCE, math.nan),
                            np.zeros((6, 6)))


@dataclass
class Verifier:
    """Verify candidates with `options` (a `configs/verify` config); `radius_m`: a candidate
    that registers farther away than this is another place (the revisit radius)."""

    options: VerifyOptions = field(default_factory=VerifyOptions)
    radius_m: float = 10.0

    def geometry(self, points: np.ndarray, gravity: np.ndarray | None = None) -> ScanGeometry:
        """A scan's verification geometry, once per scan (`scan_geometry`)."""
        return scan_geometry(points, self.options, gravity)

    def verify(self, query: ScanGeometry, candidates: Sequence[ScanGeometry],
               yaws: Sequence[Sequence[float]] | None = None) -> list[Verification]:
        """Each candidate registered to the query, from the yaw hypotheses `yaws[j]` (radians,
        the rotation of T_query_from_candidate the candidate's method suggests; [0] when it
        suggests none)."""
        yaws = yaws if yaws is not None else [[0.0]] * len(candidates)
        return [self.verify_pair(query, c, list(y) or [0.0])
                for c, y in zip(candidates, yaws, strict=True)]

    def verify_pair(self, query: ScanGeometry, candidate: ScanGeometry,
                    yaws: list[float]) -> Verification:
        start = time.perf_counter()
        o = self.options
        if len(query.fine) < MIN_POINTS or len(candidate.fine) < MIN_POINTS:
            return NOT_VERIFIED
        guess = best_guess(query.birdseye, candidate.birdseye, yaws, o)
        transform = guess.transform
        if o.coarse_iters > 0:
            transform = align(query.voxel_map("coarse"), candidate.coarse, transform,
                              o.coarse_corr_m, o.coarse_iters).transform
        fine = align(query.voxel_map("fine"), candidate.fine, transform, o.fine_corr_m,
                     o.fine_iters)
        levelled = fine.transform
        over_c, rmse_c = self._overlap(candidate.sample, levelled, query)
        over_q, rmse_q = self._overlap(query.sample, np.linalg.inv(levelled), candidate)
        # back to the scans' own frames: p_q = Lq^-1 T_lev Lc p_c
        lq, lc = np.eye(4), np.eye(4)
        lq[:3, :3], lc[:3, :3] = query.level, candidate.level
        transform = np.linalg.inv(lq) @ levelled @ lc
        b = np.zeros((6, 6))
        b[:3, :3] = b[3:, 3:] = candidate.level  # the Hessian's frame: levelled -> own
        information = b.T @ fine.hessian @ b
        translation = float(np.linalg.norm(transform[:3, 3]))
        evidence = {
            "overlap_query": over_q, "overlap_candidate": over_c,
            "inliers": float(fine.inliers), "rmse_m": 0.5 * (rmse_q + rmse_c),
            "translation_m": translation,
            "yaw_deg": math.degrees(math.atan2(transform[1, 0], transform[0, 0])),
            "bev_peak": guess.peak, "bev_sharpness": guess.sharpness,
            "iterations": float(fine.iterations),
        }
        score = min(over_q, over_c) if translation <= self.radius_m else 0.0
        return Verification(transform, float(score), evidence, information,
                            time.perf_counter() - start)

    def _overlap(self, sample: np.ndarray, transform: np.ndarray,
                 other: ScanGeometry) -> tuple[float, float]:
        """The share of `sample` (moved by `transform`) within `overlap_m` of `other`'s fine
        points, and the RMS distance of those that are."""
        moved = sample @ transform[:3, :3].T + transform[:3, 3]
        sq = nearest_squared(other.fine.tree, moved)
        near = sq < self.options.overlap_m ** 2
        share = float(near.mean()) if len(sq) else 0.0
        rmse = float(np.sqrt(sq[near].mean())) if near.any() else self.options.overlap_m
        return share, rmse


def rank(verifications: Sequence[Verification]) -> int:
    """The verified top-1: the best score, ties to the earlier candidate (the method's order);
    -1 when there is none."""
    if not verifications:
        return -1
    scores = np.array([v.score for v in verifications])
    return int(np.argmax(scores))

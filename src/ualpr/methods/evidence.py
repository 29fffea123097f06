"""Retrieval evidence: what one network's retrieval already says about whether its top-1 is wrong.

An ensemble measures doubt with M networks. Much of the same doubt is visible in a single
retrieval: a top-1 barely above the best *other* place, a top-K scattered over the map, a top-1
whose own descriptor resembles many places (a generic corridor), a query descriptor of unusual
norm (an input unlike the training data). `retrieval_evidence` turns one retrieval into these
numbers, one row per query, by exactly the code that runs at test time (`ualpr.methods.learned`
trains its error model on rows from this function and predicts from rows of this function).

Features (`FEATURES`, grouped in `FEATURE_GROUPS` for the ablation in docs/methods.md), with
s_i the mean member cosine similarity of the i-th retrieved entry and s2' the best similarity of
an entry farther than the place radius r from the top-1 (exact, over the whole database):

* similarity: s1;
* margin: s1 - s2', s2' / s1 (1 where s1 <= 0);
* distribution: s1 - mean(s_2..K), std(s_2..K), the z-score of s1 in the top-K;
* spatial: the similarity-weighted RMS spread of the top-K positions in units of r, and the
  share of the top-K within r of the top-1;
* density (reciprocity): how generic the top-1 is. Its own descriptor's mean similarity to its
  `density_k` most similar database entries outside its place, s1 minus that, s1 minus the
  single most similar one, and log(1 + the number of entries of other places the top-1 resembles
  more than it resembles the query) (0 when the query is the top-1's nearest: a reciprocal match);
* norm: log of the query's raw descriptor norm minus the median log norm of the database;
* native: the base method's own uncertainty (-s1 for Standard, member variance, ...).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from ualpr.embeddings import Embeddings
from ualpr.errors import UalprError
from ualpr.methods.scores import NO_OTHER_PLACE, spread_uncertainty, zscore_uncertainty

__all__ = ["DEFAULT_FEATURES", "FEATURES", "FEATURE_GROUPS", "retrieval_evidence"]

FEATURE_GROUPS: dict[str, tuple[str, ...]] = {
    "similarity": ("s1",),
    "margin": ("margin", "ratio"),
    "distribution": ("gap_to_mean", "topk_std", "zscore"),
    "spatial": ("spread", "agreement"),
    "density": ("top1_density", "s1_over_density", "s1_over_nearest", "reciprocal_rank"),
    "norm": ("log_norm",),
    "native": ("native",),
}
FEATURES: tuple[str, ...] = tuple(f for group in FEATURE_GROUPS.values() for f in group)
# What `standard+learned` reads by default: chosen on the training world alone, by leave-one-
# source-out over its evidence (docs/methods.md); the other features stay in the evidence rows
# for the ablation and for configs that ask for them.
DEFAULT_FEATURES: tuple[str, ...] = ("s1", *FEATURE_GROUPS["density"], "native")


def retrieval_evidence(
    query: Embeddings, database: Embeddings, indices: torch.Tensor, scores: torch.Tensor,
    native: torch.Tensor, *, top_k: int = 10, density_k: int = 5,
    place_radius_m: float | None = None, chunk_size: int = 256,
) -> torch.Tensor:
    """The evidence rows (Nq, len(FEATURES)), float64, of one retrieval.

    `indices` / `scores` (Nq, K') are the retrieval (best first, K' >= 2 unless the database
    holds one entry) with mean member cosine `scores`; `native` (Nq,) the method's uncertainty.
    The database needs positions and a place radius (`Embeddings.with_positions`, or
    `place_radius_m`).
    """
    if database.positions is None:
        raise UalprError("retrieval evidence needs the database positions (Embeddings.positions)")
    radius = place_radius_m if place_radius_m is not None else database.place_radius_m
    if radius is None or not radius > 0:
        raise UalprError("retrieval evidence needs a place radius > 0 (place_radius_m)")
    nq = indices.shape[0]
    s = scores.double().cpu()
    idx = indices.cpu()
    k = min(top_k, s.shape[1])
    s1 = s[:, 0]
    pos = database.positions.double().cpu()
    top_pos = pos[idx[:, :k]]  # (Nq, k, 2)
    near_top1 = (top_pos - top_pos[:, :1]).norm(dim=-1) <= radius
    second, density, nearest, above = _second_place_and_density(
        query, database, idx[:, 0], pos, radius, density_k, chunk_size, s1)
    rest = s[:, 1:k]
    if rest.shape[1]:
        gap = s1 - rest.mean(dim=1)
        std = rest.std(dim=1, correction=0)
    else:
        gap = torch.zeros(nq, dtype=torch.float64)
        std = torch.zeros(nq, dtype=torch.float64)
    ratio = torch.where(s1 > 0, second / torch.where(s1 > 0, s1, 1.0), torch.ones_like(s1))
    columns = {
        "s1": s1,
        "margin": s1 - second,
        "ratio": ratio,
        "gap_to_mean": gap,
        "topk_std": std,
        "zscore": zscore_uncertainty(s[:, :k]),
        "spread": spread_uncertainty(s[:, :k], top_pos) / radius,
        "agreement": near_top1.double().mean(dim=1),
        "top1_density": density,
        "s1_over_density": s1 - density,
        "s1_over_nearest": s1 - nearest,
        "reciprocal_rank": torch.log1p(above),
        "log_norm": _log_norm(query) - torch.quantile(_log_norm(database), 0.5),
        "native": native.double().cpu().reshape(nq),
    }
    return torch.stack([columns[f] for f in FEATURES], dim=1)


def _log_norm(e: Embeddings) -> torch.Tensor:
    """Per entry, the log of its raw descriptor norm, averaged over members."""
    norms = e.mean.double().norm(dim=-1).clamp(min=1e-12)  # (M, N)
    return norms.log().mean(dim=0).cpu()


def _second_place_and_density(
    query: Embeddings, database: Embeddings, top1: torch.Tensor, pos: torch.Tensor,
    radius: float, density_k: int, chunk_size: int, s1: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per query, s2' (the best similarity outside the top-1's place, `NO_OTHER_PLACE` where
    the database has no other place), the top-1's density (the mean similarity of the top-1's
    descriptor to its `density_k` nearest entries outside its place), its nearest such entry's
    similarity (both `NO_OTHER_PLACE` where there are none), and how many such entries are more
    similar to the top-1 than `s1`, in one pass over the database per chunk of queries."""
    q = F.normalize(query.mean.double(), dim=-1)  # (M, Nq, L)
    d = F.normalize(database.mean.double(), dim=-1)  # (M, N, L)
    members, n = d.shape[0], d.shape[1]
    device = d.device
    pos = pos.to(device)
    out_second = torch.empty(q.shape[1], dtype=torch.float64)
    out_density = torch.empty(q.shape[1], dtype=torch.float64)
    out_nearest = torch.empty(q.shape[1], dtype=torch.float64)
    out_above = torch.empty(q.shape[1], dtype=torch.float64)
    take = min(density_k, n)
    for begin in range(0, q.shape[1], chunk_size):
        end = min(begin + chunk_size, q.shape[1])
        t = top1[begin:end].to(device)
        sims = torch.einsum("mql,mnl->qn", q[:, begin:end], d) / members
        own = torch.einsum("mql,mnl->qn", d[:, t], d) / members
        near = torch.cdist(pos[t], pos) <= radius
        sims.masked_fill_(near, -math.inf)
        own.masked_fill_(near, -math.inf)
        best = sims.max(dim=1).values
        out_second[begin:end] = torch.where(torch.isfinite(best), best, NO_OTHER_PLACE).cpu()
        nearest = own.topk(take, dim=1).values
        valid = torch.isfinite(nearest)
        count = valid.sum(dim=1)
        total = torch.where(valid, nearest, 0.0).sum(dim=1)
        mean = torch.where(count > 0, total / count.clamp(min=1), NO_OTHER_PLACE)
        out_density[begin:end] = mean.cpu()
        out_nearest[begin:end] = torch.where(count > 0, nearest[:, 0], NO_OTHER_PLACE).cpu()
        out_above[begin:end] = (own > s1[begin:end, None].to(device)).sum(dim=1).double().cpu()
    return out_second, out_density, out_nearest, out_above

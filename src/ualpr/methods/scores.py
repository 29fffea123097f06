"""Training-free uncertainty scores: read off a retrieval's results and the database positions.

An ensemble buys its uncertainty with M networks. These scores cost one network and one top-K
retrieval, because the ambiguity of a retrieval is visible in the retrieval itself:

* **spread** (metres): how far apart the top-K retrieved database places are, weighted by their
  similarity, U = sqrt(sum_i w_i |p_i - p_bar|^2 / sum_i w_i), w_i = max(s_i, 0) (uniform where
  every w_i is 0), p_bar = sum_i w_i p_i / sum_i w_i. If the top-K agree on one place, U is small.
* **margin**: U = -(s1 - s2), s2 the best similarity of a *distinct place*: the best database entry
  farther than `place_radius_m` from the top-1's position (exact, over the whole database, not
  only the top-K). A database with no other place gives s2 = -1, the lowest cosine.
* **ratio**: U = s2 / s1 (Lowe's ratio test; 1 where s1 <= 0, as uncertain as a tie).
* **zscore**: how much the top-1 stands out of the top-K similarity distribution,
  U = -(s1 - mean(s_2..K)) / std(s_2..K), population std floored at 1e-6 (databases of fewer
  than 3 entries); a database of one entry gives U = 0.

Similarities are the mean member cosine similarities of `ualpr.evaluation.retrieval`, so the
scores apply unchanged to one network or to an ensemble's members. `SCORES` maps each name to
its function; `training_free_match` is the matcher that uses them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ualpr.embeddings import Embeddings, Matches
from ualpr.errors import UalprError
from ualpr.evaluation.retrieval import cosine_topk

__all__ = ["SCORES", "ScoreInputs", "margin_uncertainty", "ratio_uncertainty",
           "second_place_similarity", "spread_uncertainty", "training_free_match",
           "zscore_uncertainty"]

STD_FLOOR = 1e-6
NO_OTHER_PLACE = -1.0  # s2 where the database holds no entry outside the top-1's place


# --------------------------------------------------------------------------- the scores
def spread_uncertainty(scores: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
    """Similarity-weighted RMS distance (metres) of the top-K positions (Nq, K, 2) from their
    weighted mean; `scores` (Nq, K) are the similarities."""
    w = scores.double().clamp(min=0.0)
    w = torch.where(w.sum(dim=1, keepdim=True) > 0, w, torch.ones_like(w))
    total = w.sum(dim=1)
    pos = positions.double()
    mean = (w[..., None] * pos).sum(dim=1) / total[:, None]
    sq = ((pos - mean[:, None, :]) ** 2).sum(dim=-1)
    return ((w * sq).sum(dim=1) / total).sqrt()


def zscore_uncertainty(scores: torch.Tensor) -> torch.Tensor:
    """-(s1 - mean(s_2..K)) / std(s_2..K) from the top-K similarities (Nq, K), best first."""
    s = scores.double()
    if s.shape[1] < 2:
        return torch.zeros(s.shape[0], dtype=torch.float64)
    rest = s[:, 1:]
    std = rest.std(dim=1, correction=0).clamp(min=STD_FLOOR)
    return -(s[:, 0] - rest.mean(dim=1)) / std


def margin_uncertainty(s1: torch.Tensor, s2: torch.Tensor) -> torch.Tensor:
    """-(s1 - s2): a small margin over the best other place is an uncertain match."""
    return -(s1.double() - s2.double())


def ratio_uncertainty(s1: torch.Tensor, s2: torch.Tensor) -> torch.Tensor:
    """s2 / s1 (1 where s1 <= 0)."""
    s1, s2 = s1.double(), s2.double()
    return torch.where(s1 > 0, s2 / torch.where(s1 > 0, s1, 1.0), torch.ones_like(s1))


def second_place_similarity(
    query: Embeddings, database: Embeddings, top1: torch.Tensor, radius_m: float,
    chunk_size: int = 256,
) -> torch.Tensor:
    """Per query, the best mean cosine similarity among database entries farther than
    `radius_m` from the top-1's position (`NO_OTHER_PLACE` where there is none).

    Exact over the whole database (a chunk of queries x database at a time): the second place
    can rank far below the top-K when one place fills the top of the list.
    """
    positions = _positions(database, "margin / ratio")
    q = F.normalize(query.mean.double(), dim=-1)  # (M, Nq, L)
    d = F.normalize(database.mean.double(), dim=-1)
    members = q.shape[0]
    pos = positions.to(q.device)
    out = torch.empty(q.shape[1], dtype=torch.float64)
    for begin in range(0, q.shape[1], chunk_size):
        end = min(begin + chunk_size, q.shape[1])
        sims = torch.einsum("mql,mnl->qn", q[:, begin:end], d) / members
        anchor = pos[top1[begin:end].to(q.device)]  # (c, 2)
        near = torch.cdist(anchor, pos) <= radius_m
        sims.masked_fill_(near, float("-inf"))
        best = sims.max(dim=1).values
        out[begin:end] = torch.where(torch.isfinite(best), best, NO_OTHER_PLACE).cpu()
    return out


# --------------------------------------------------------------------------- the registry
@dataclass
class ScoreInputs:
    """What a score may read: the retrieval (top-K, best first) and the two embedding sets."""

    query: Embeddings
    database: Embeddings
    indices: torch.Tensor  # (Nq, K') into the database
    scores: torch.Tensor  # (Nq, K') mean cosine similarities
    top_k: int
    place_radius_m: float | None


def _positions(database: Embeddings, what: str) -> torch.Tensor:
    if database.positions is None:
        raise UalprError(f"the {what} score needs the database positions "
                         "(Embeddings.positions; the protocols and ualpr.Localizer set them)")
    return database.positions


def _radius(inputs: ScoreInputs) -> float:
    radius = inputs.place_radius_m
    if radius is None:
        radius = inputs.database.place_radius_m
    if radius is None:
        raise UalprError("the margin / ratio score needs a place radius: set the option "
                         "place_radius_m, or give the database Embeddings a place_radius_m")
    return float(radius)


def _spread(x: ScoreInputs) -> torch.Tensor:
    positions = _positions(x.database, "spread")
    idx = x.indices[:, : x.top_k]
    return spread_uncertainty(x.scores[:, : x.top_k], positions[idx.to(positions.device)])


def _second(x: ScoreInputs) -> torch.Tensor:
    return second_place_similarity(x.query, x.database, x.indices[:, 0], _radius(x))


def _margin(x: ScoreInputs) -> torch.Tensor:
    return margin_uncertainty(x.scores[:, 0].cpu(), _second(x))


def _ratio(x: ScoreInputs) -> torch.Tensor:
    return ratio_uncertainty(x.scores[:, 0].cpu(), _second(x))


def _zscore(x: ScoreInputs) -> torch.Tensor:
    return zscore_uncertainty(x.scores[:, : x.top_k])


SCORES: dict[str, Callable[[ScoreInputs], torch.Tensor]] = {
    "spread": _spread, "margin": _margin, "ratio": _ratio, "zscore": _zscore,
}


def training_free_match(
    query: Embeddings, database: Embeddings, k: int, score: str, *, top_k: int = 10,
    place_radius_m: float | None = None,
) -> Matches:
    """Mean-cosine top-k retrieval (as `mean_cosine_match`) with U = the training-free `score`.

    `top_k` is the K of spread and zscore (at most the database size); `place_radius_m` the
    radius of one place for margin and ratio (None: the database's, set by the protocol).
    """
    if score not in SCORES:
        raise UalprError(f"unknown training-free score {score!r} (known: {', '.join(SCORES)})")
    if top_k < 2:
        raise UalprError(f"the top-K of a training-free score must be >= 2, got {top_k}")
    indices, scores = cosine_topk(query.mean, database.mean, max(k, top_k))
    unc = SCORES[score](ScoreInputs(query, database, indices, scores, top_k, place_radius_m))
    return Matches(indices=indices[:, :k], scores=scores[:, :k],
                   uncertainty=unc.to(scores.device, scores.dtype),
                   similarity_uncertainty=-scores[:, 0])

"""Exact (chunked) and optional faiss cosine retrieval over multi-member descriptors.

Every method that ranks by similarity (Standard, MC Dropout, Deep Ensembles, descriptor files)
ranks by the *mean over members of the cosine similarity* (REFERENCE.md, "Methods"):
score(q, d) = (1/M) sum_m <q_m / |q_m|, d_m / |d_m|>. Concatenating the M unit-length member
descriptors turns the sum into one inner product, so one matrix product (or one faiss
inner-product index) serves any M and no (M, Nq, Nd) tensor is ever built; the division by M comes
after the product, so pairs with exactly equal similarity sums stay exactly tied.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F

from ualpr.embeddings import Embeddings, Matches
from ualpr.evaluation import faiss_backend

__all__ = ["cosine_topk", "mean_cosine_match", "member_similarities", "stable_topk",
           "unit_rows"]

Backend = Literal["exact", "faiss"]


def _as_members(x: torch.Tensor, name: str) -> torch.Tensor:
    if x.ndim == 2:
        x = x.unsqueeze(0)
    if x.ndim != 3:
        raise ValueError(f"{name} descriptors must be (M, N, L) or (N, L), got {tuple(x.shape)}")
    if not torch.isfinite(x).all():
        raise ValueError(f"{name} descriptors contain NaN or inf")
    return x


def _check_pair(query: torch.Tensor, database: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    q, d = _as_members(query, "query"), _as_members(database, "database")
    if q.shape[0] != d.shape[0] or q.shape[2] != d.shape[2]:
        raise ValueError(
            f"query (M, N, L) = {tuple(q.shape)} and database {tuple(d.shape)} differ in M or L"
        )
    return q, d


_EPS = 1e-12  # F.normalize's: a row with a smaller norm is not made unit length


def unit_rows(x: torch.Tensor) -> torch.Tensor:
    """`x / |x|` along the last axis, whatever the descriptors' scale.

    `F.normalize` computes |x| in x's dtype: float32 rows of 1e20 or more overflow it (inf, and
    every cosine becomes 0), rows of 1e-20 or less underflow it (below its 1e-12 floor, and the
    row is not made unit length). Those rows alone are first divided by their largest absolute
    value, which changes no direction; every other row is `F.normalize`'s, bit for bit.
    """
    unit = F.normalize(x, dim=-1)
    norm = torch.linalg.vector_norm(x, dim=-1)
    odd = ~torch.isfinite(norm) | ((norm < _EPS) & (x != 0).any(dim=-1))
    if bool(odd.any()):
        rows = x[odd]
        unit[odd] = F.normalize(rows / rows.abs().amax(dim=-1, keepdim=True), dim=-1)
    return unit


def _concat_unit(x: torch.Tensor) -> torch.Tensor:
    """(M, N, L) -> (N, M L): unit-length members side by side.

    The inner product of two such rows is M times the mean member cosine similarity (scaling by
    1/sqrt(M) first would be the same in exact arithmetic but rounds tied sums apart). A zero
    descriptor stays zero (similarity 0 to everything) rather than becoming NaN.
    """
    m, n, length = x.shape
    unit = unit_rows(x)
    return unit.permute(1, 0, 2).reshape(n, m * length)


def stable_topk(scores: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Top-k per row, best first, ties broken by the lowest column index.

    `torch.topk` is neither stable nor deterministic on ties (which tied entries it keeps at the
    k-th place, and in which order). Fix both cheaply: take the best k + 1; where the (k+1)-th is
    below the k-th, topk's first k are the right set and only their order needs fixing. A row
    whose (k+1)-th ties the k-th value v keeps every entry > v and the lowest-indexed entries == v.
    Then the k kept entries are put in index order and stable-sorted by score.
    """
    if k >= scores.shape[1]:
        index = torch.arange(scores.shape[1], device=scores.device).expand(scores.shape[0], -1)
    else:
        top = torch.topk(scores, k + 1, dim=1, sorted=True)
        index = top.indices[:, :k]
        kth = top.values[:, k - 1 : k]
        excess = (top.values[:, k] == top.values[:, k - 1]).nonzero()[:, 0]
        if excess.numel():  # more ties at the k-th value than room: rebuild those rows' sets
            rows, v = scores[excess], kth[excess]
            tied = rows == v
            room = k - (rows > v).sum(dim=1, keepdim=True)
            keep = (rows > v) | (tied & (torch.cumsum(tied, dim=1) <= room))
            index = index.clone()
            index[excess] = keep.nonzero()[:, 1].reshape(-1, k)
    index = index.sort(dim=1).values
    values = scores.gather(1, index)
    values, order = torch.sort(values, dim=1, descending=True, stable=True)
    return index.gather(1, order), values


def cosine_topk(
    query: torch.Tensor,
    database: torch.Tensor,
    k: int,
    chunk_size: int = 4096,
    backend: Backend = "exact",
) -> tuple[torch.Tensor, torch.Tensor]:
    """The k database entries of highest mean cosine similarity for every query.

    `query` (M, Nq, L) and `database` (M, Nd, L) hold M members or passes ((N, L) means M = 1).
    Returns `indices` (Nq, k') long and `scores` (Nq, k') float, best first, k' = min(k, Nd).

    backend "exact" computes in the descriptors' dtype (float32 for integer input) on their
    device, `chunk_size` queries at a time, so the largest similarity block is chunk_size x Nd;
    equal scores are ordered by the lowest database index (deterministic, stable). backend
    "faiss" uses a flat inner-product index (the same scores up to rounding; tie order is
    faiss's); it needs the optional `faiss` package.
    """
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    q, d = _check_pair(query, database)
    dtype = torch.promote_types(q.dtype, d.dtype)
    dtype = dtype if dtype.is_floating_point else torch.float32
    q, d = q.to(dtype), d.to(dtype)
    num_db = d.shape[1]
    if num_db == 0:
        raise ValueError("the database is empty")
    k = min(k, num_db)
    q_cat, d_cat = _concat_unit(q), _concat_unit(d)
    members = q.shape[0]
    if backend == "faiss":
        indices, scores = faiss_backend.search(faiss_backend.build_flat(_numpy(d_cat)),
                                               _numpy(q_cat), k)
        device = q_cat.device
        return (torch.from_numpy(indices).long().to(device),
                torch.from_numpy(scores).to(device) / members)
    if backend != "exact":
        raise ValueError(f"unknown retrieval backend {backend!r}: use 'exact' or 'faiss'")
    return _exact_topk(q_cat, d_cat, k, members, chunk_size)


def _exact_topk(
    q_cat: torch.Tensor, d_cat: torch.Tensor, k: int, members: int, chunk_size: int,
    copy_transpose: bool = True,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Top-k of concatenated unit rows (`_concat_unit`): scores = inner product / `members`.

    The one exact search, shared by `cosine_topk` and `index.SearchIndex` (which passes a
    prefix of its row buffer as `d_cat`): `chunk_size` query rows at a time, `stable_topk`'s
    tie order. `cosine_topk` makes the transpose contiguous as ualpr always did (a transposed
    view takes another BLAS path for single-row chunks, whose sums differ in the last bits, and
    the committed benchmark results are bit-for-bit those of the contiguous product); a growing
    map searched one scan at a time (`copy_transpose=False`) must not copy itself per query.
    """
    indices, scores = [], []
    d_t = d_cat.T.contiguous() if copy_transpose else d_cat.T
    for begin in range(0, q_cat.shape[0], chunk_size):
        block = q_cat[begin : begin + chunk_size] @ d_t
        if members > 1:
            block /= members
        idx, val = stable_topk(block, k)
        indices.append(idx)
        scores.append(val)
    if not indices:
        empty = torch.empty(0, k, device=q_cat.device)
        return empty.long(), empty.to(q_cat.dtype)
    return torch.cat(indices), torch.cat(scores)


def _numpy(x: torch.Tensor) -> np.ndarray:
    return x.detach().cpu().float().contiguous().numpy()


def member_similarities(
    query: torch.Tensor, database: torch.Tensor, database_index: torch.Tensor
) -> torch.Tensor:
    """Per-member cosine similarity (M, Nq) between query i and database entry database_index[i].

    Its mean over members is the retrieval score; its variance over members is the ensemble
    disagreement about that pair.
    """
    q, d = _check_pair(query, database)
    database_index = torch.as_tensor(database_index, dtype=torch.long, device=d.device)
    if database_index.shape != (q.shape[1],):
        raise ValueError(
            f"database_index must be ({q.shape[1]},), got {tuple(database_index.shape)}"
        )
    chosen = d.index_select(1, database_index)
    return (unit_rows(q.float()) * unit_rows(chosen.float())).sum(-1)


def mean_cosine_match(
    query: Embeddings,
    database: Embeddings,
    k: int,
    uncertainty: Literal["similarity", "variance"] = "similarity",
    chunk_size: int = 4096,
    backend: Backend = "exact",
) -> Matches:
    """The default matcher: rank by mean member cosine similarity, top-k per query.

    `similarity_uncertainty` is always -(top-1 mean cosine similarity), the paper's Standard /
    Ensemble uncertainty. `uncertainty` is that too (`"similarity"`, the default and the paper's
    best), or `"variance"`: the population variance over the M members of the cosine similarity
    between the query and its top-1 match (needs M >= 2).
    """
    if uncertainty not in ("similarity", "variance"):
        raise ValueError(f"unknown uncertainty {uncertainty!r}: use 'similarity' or 'variance'")
    if uncertainty == "variance" and query.num_members < 2:
        raise ValueError("uncertainty='variance' needs embeddings with at least 2 members")
    indices, scores = cosine_topk(query.mean, database.mean, k, chunk_size, backend)
    sim_unc = -scores[:, 0]
    if uncertainty == "similarity":
        unc = sim_unc.clone()
    else:
        per_member = member_similarities(query.mean, database.mean, indices[:, 0])
        unc = per_member.var(dim=0, correction=0)
    return Matches(indices=indices, scores=scores, uncertainty=unc, similarity_uncertainty=sim_unc)

"""The one place that talks to faiss: a lazy import, flat and IVF inner-product indexes, search.

faiss is optional (`pip install 'ualpr[faiss]'`); nothing imports it until an index is built.
Rows are the concatenated unit member descriptors of `retrieval._concat_unit`, so an inner
product is M times the mean member cosine similarity. Thread counts are faiss's defaults.
"""

from __future__ import annotations

from types import ModuleType
from typing import Any

import numpy as np

from ualpr.errors import UalprError

__all__ = ["available", "build_flat", "build_ivf", "import_faiss", "search"]


def import_faiss() -> ModuleType:
    """The faiss module, or a one-line UalprError naming the extra that installs it."""
    try:
        import faiss
    except ImportError as exc:
        raise UalprError("faiss is not installed: pip install 'ualpr[faiss]'") from exc
    return faiss


def available() -> bool:
    try:
        import_faiss()
    except UalprError:
        return False
    return True


def build_flat(rows: np.ndarray) -> Any:
    """An exact inner-product index holding `rows` (n, d) float32 as ids 0..n-1."""
    faiss = import_faiss()
    index = faiss.IndexFlatIP(rows.shape[1])
    if len(rows):
        index.add(np.ascontiguousarray(rows, dtype=np.float32))
    return index


def build_ivf(rows: np.ndarray, nlist: int, train_rows: int, seed: int) -> Any:
    """An IVF-flat inner-product index over `rows` (n, d), ids 0..n-1.

    k-means (spherical, faiss's default for inner product) runs on `train_rows` rows drawn
    without replacement with numpy's generator seeded by `seed`, and faiss's k-means seed is
    `seed` too, so the same rows and seed give the same index.
    """
    faiss = import_faiss()
    n, dim = rows.shape
    if not 1 <= nlist <= n:
        raise ValueError(f"faiss-ivf needs 1 <= nlist <= entries, got nlist {nlist}, {n} entries")
    rows = np.ascontiguousarray(rows, dtype=np.float32)
    quantizer = faiss.IndexFlatIP(dim)
    index = faiss.IndexIVFFlat(quantizer, dim, nlist, faiss.METRIC_INNER_PRODUCT)
    index.cp.seed = seed
    index.cp.spherical = True
    train_rows = min(max(train_rows, nlist), n)
    if train_rows < n:
        pick = np.sort(np.random.default_rng(seed).choice(n, train_rows, replace=False))
        sample = rows[pick]
    else:
        sample = rows
    index.train(sample)
    index.add(rows)
    return index  # faiss's wrapper keeps a reference to the quantizer in the index


def search(
    index: Any, query: np.ndarray, k: int, *, limit: int | None = None, nprobe: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(indices (q, k) int64, inner products (q, k) float32); -1 marks a slot faiss left empty.

    `limit` restricts the search to ids < limit (an `IDSelectorRange`); `nprobe` is the number
    of inverted lists an IVF index visits.
    """
    faiss = import_faiss()
    query = np.ascontiguousarray(query, dtype=np.float32)
    selector = faiss.IDSelectorRange(0, limit) if limit is not None else None
    params = None
    if nprobe is not None:
        params = faiss.SearchParametersIVF(nprobe=nprobe)
    elif selector is not None:
        params = faiss.SearchParameters()
    if selector is not None:
        params.sel = selector
    scores, indices = index.search(query, k, params=params)
    del selector  # referenced until the search has returned
    return indices, scores

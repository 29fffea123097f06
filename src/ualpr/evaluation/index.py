"""A growing map of descriptors searched by mean member cosine similarity (`SearchIndex`).

Entries are the concatenated unit member descriptors of `retrieval._concat_unit`, kept in one
float32 row buffer that grows geometrically (x1.5), so adding a scan is amortised O(1) and the
map is never re-concatenated. Ids are the insertion order 0..len-1, and `search(limit=n)` looks
only at the ids below n: the prefix of entries older than a localiser's exclusion window.

Kinds. "exact" is `cosine_topk`'s search (the same code, `retrieval._exact_topk`, on a prefix of
the buffer): the same indices and scores, ties to the lowest id. "faiss-flat" is faiss's exact
inner-product index (scores equal up to rounding, faiss's tie order). "faiss-ivf" is an inverted
file: k-means splits the map into `nlist` cells and a query scans only the `nprobe` cells whose
centroids are nearest, so its cost is about nprobe / nlist of an exact scan, at the price of
missing a true neighbour that lies in an unvisited cell. "auto" is exact up to `faiss_above`
entries (an exact scan of 50,000 256-d entries is a few ms) and IVF beyond, when faiss is
installed; under "auto" a search whose `limit` leaves at most `faiss_above` entries is exact
too. faiss is optional and imported only when a faiss kind is needed.

IVF training. The IVF is trained once, when it is first needed (the first search after the map
passes `faiss_above` for "auto", the first search for "faiss-ivf"), on a seeded sample of
min(len, 64 nlist) of the entries present then; entries added later go into the trained index
directly (their cells are not re-balanced: a map that grows far past its training size is
better rebuilt). nlist defaults to 4 sqrt(n) (at most n / 39, faiss's minimum training points
per cell) and nprobe to NPROBE_DEFAULT_FRACTION of nlist (at least NPROBE_MIN).

Measured (`benchmarks/bench_localize.py`, 2 CPU cores shared with other work, faiss-cpu 1.16.1):
a 1,000,000-entry map of 256-d descriptors of a revisited route (places clustered, visits and
queries noisy copies; not uniform noise, on which IVF recall says nothing) gets nlist 4000,
nprobe 63: 1.3 ms per single-scan top-10 query (exact: 98.5 ms), recall@10 0.991 against exact,
built (add + training) in 144 s. On that data nprobe 16 already gives 0.98 and 8 gives 0.955;
the default takes nlist / 64 for a margin on harder data, at ~1 ms. A smaller nlist (1000) was
worse, not just slower to probe: a cell then mixes unrelated places, its centroid is near
nothing, and nprobe 128 reached only 0.97. Recall depends on the data (20,000 noisier 32-d
vectors around 2,000 centres gave 0.69 with the defaults, nlist 512, nprobe 8): check it on your own
descriptors before relying on the defaults (`nlist=` / `nprobe=` override them).
"""

from __future__ import annotations

import math

import torch

from ualpr.evaluation import faiss_backend
from ualpr.evaluation.retrieval import _as_members, _concat_unit, _exact_topk

__all__ = ["SearchIndex", "default_nlist", "default_nprobe"]

KINDS = ("exact", "faiss-flat", "faiss-ivf", "auto")

TRAIN_ROWS_PER_LIST = 64
NPROBE_DEFAULT_FRACTION = 1 / 64
NPROBE_MIN = 8
EXACT_BLOCK = 1 << 26  # largest exact similarity block, in floats (256 MiB)


def default_nlist(entries: int) -> int:
    """IVF cells for a map of `entries`: about 4 sqrt(n), at most n / 39, at least 1."""
    return max(1, min(round(4 * math.sqrt(entries)), entries // 39))


def default_nprobe(nlist: int) -> int:
    """IVF cells visited per query: nlist / 64, at least NPROBE_MIN, at most nlist."""
    return min(nlist, max(NPROBE_MIN, math.ceil(nlist * NPROBE_DEFAULT_FRACTION)))


class SearchIndex:
    """A growing map of M-member, L-dimensional descriptors, searched by mean member cosine.

    `kind`: "exact", "faiss-flat", "faiss-ivf", or "auto" (exact up to `faiss_above` entries,
    then faiss IVF if faiss is importable, else exact). `nlist` / `nprobe` override the IVF
    defaults (`default_nlist` of the entries at training, `default_nprobe` of nlist); `seed`
    fixes the IVF training sample and faiss's k-means, so a fixed seed gives the same index.
    Descriptors are stored and searched as float32 on the CPU (a faiss index keeps a second
    copy of the rows: 1 GB per million 256-d entries each); results come back on the query's
    device.
    """

    def __init__(
        self,
        members: int,
        dim: int,
        kind: str = "auto",
        *,
        faiss_above: int = 50_000,
        nlist: int | None = None,
        nprobe: int | None = None,
        seed: int = 0,
    ) -> None:
        if members < 1 or dim < 1:
            raise ValueError(f"members and dim must be >= 1, got members={members}, dim={dim}")
        if kind not in KINDS:
            raise ValueError(f"unknown index kind {kind!r}: use one of {', '.join(KINDS)}")
        if faiss_above < 0:
            raise ValueError(f"faiss_above must be >= 0, got {faiss_above}")
        for name, value in (("nlist", nlist), ("nprobe", nprobe)):
            if value is not None and value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        if kind in ("faiss-flat", "faiss-ivf"):
            faiss_backend.import_faiss()  # a missing faiss fails here, in one line
        self.members, self.dim, self.kind = members, dim, kind
        self.faiss_above, self.seed = faiss_above, seed
        self._nlist_arg, self._nprobe_arg = nlist, nprobe
        self._rows = torch.empty(0, members * dim, dtype=torch.float32)
        self._len = 0
        self._faiss: object | None = None
        self._faiss_kind: str | None = None
        self._faiss_ok: bool | None = None
        self._nlist: int | None = None
        self._nprobe: int | None = None

    def __len__(self) -> int:
        return self._len

    def __repr__(self) -> str:
        return (f"SearchIndex(members={self.members}, dim={self.dim}, kind={self.kind!r}, "
                f"entries={self._len}, in_use={self.kind_in_use!r})")

    @property
    def kind_in_use(self) -> str:
        """What serves the next search: "exact", "faiss-flat" or "faiss-ivf"."""
        if self._faiss_kind is not None:
            return self._faiss_kind
        if self.kind != "auto":
            return self.kind
        if self._len > self.faiss_above:
            if self._faiss_ok is None:
                self._faiss_ok = faiss_backend.available()
            if self._faiss_ok:
                return "faiss-ivf"
        return "exact"

    @property
    def nlist(self) -> int | None:
        """IVF cells of the trained IVF index (None before training / for other kinds)."""
        return self._nlist

    @property
    def nprobe(self) -> int | None:
        """IVF cells each query visits (None before training / for other kinds)."""
        return self._nprobe

    def add(self, mean: torch.Tensor) -> None:
        """Append descriptors (M, n, L) (or (n, L) when M = 1); they get the next n ids."""
        x = self._check(mean, "map")
        n = x.shape[1]
        if n == 0:
            return
        rows = _concat_unit(x.detach().to("cpu", torch.float32))
        need = self._len + n
        if need > self._rows.shape[0]:
            grown = torch.empty(max(need, self._rows.shape[0] * 3 // 2, 1024), self._rows.shape[1])
            grown[: self._len] = self._rows[: self._len]
            self._rows = grown
        self._rows[self._len : need] = rows
        if self._faiss is not None:
            self._faiss.add(self._rows[self._len : need].numpy())  # type: ignore[attr-defined]
        self._len = need

    def search(
        self, query: torch.Tensor, k: int, *, limit: int | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The k entries of highest mean member cosine for each query, best first.

        `query` (M, q, L) or (q, L). Returns indices (q, k') long and scores (q, k') float32,
        k' = min(k, entries searched). `limit`: only ids < limit are searched (limit 0, like an
        empty map, gives (q, 0) results).
        """
        if k < 1:
            raise ValueError(f"k must be >= 1, got {k}")
        if limit is not None and limit < 0:
            raise ValueError(f"limit must be >= 0, got {limit}")
        q = self._check(query, "query")
        n = self._len if limit is None else min(limit, self._len)
        k = min(k, n)
        device = query.device
        if k == 0:
            empty = torch.empty(q.shape[1], 0, device=device)
            return empty.long(), empty.float()
        q_cat = _concat_unit(q.detach().to("cpu", torch.float32))
        small = self.kind == "auto" and n <= self.faiss_above  # a prefix exact would serve
        if small or self._sync() == "exact":
            indices, scores = self._exact(q_cat, k, n)
        else:
            found, inner = faiss_backend.search(
                self._faiss, q_cat.numpy(), k, limit=None if n == self._len else n,
                nprobe=self._nprobe)
            indices, scores = torch.from_numpy(found), torch.from_numpy(inner) / self.members
            short = (indices < 0).any(dim=1).nonzero()[:, 0]
            if short.numel():  # IVF cells visited held fewer than k ids < limit: scan exactly
                indices[short], scores[short] = self._exact(q_cat[short], k, n)
        return indices.to(device), scores.to(device)

    def _exact(self, q_cat: torch.Tensor, k: int, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        chunk = max(1, min(4096, EXACT_BLOCK // n))
        return _exact_topk(q_cat, self._rows[:n], k, self.members, chunk, copy_transpose=False)

    def _check(self, x: torch.Tensor, name: str) -> torch.Tensor:
        x = _as_members(x, name)
        if x.shape[0] != self.members or x.shape[2] != self.dim:
            raise ValueError(
                f"{name} descriptors (M, N, L) = {tuple(x.shape)} do not fit this index "
                f"(members={self.members}, dim={self.dim})"
            )
        return x

    def _sync(self) -> str:
        """Build the faiss index the kind in use needs, once, from the entries present."""
        kind = self.kind_in_use
        if kind == "exact" or self._faiss is not None:
            return kind
        rows = self._rows[: self._len].numpy()
        if kind == "faiss-flat":
            self._faiss = faiss_backend.build_flat(rows)
        else:
            nlist = self._nlist_arg or default_nlist(self._len)
            if nlist > self._len:
                raise ValueError(
                    f"faiss-ivf with nlist={nlist} trains on the entries present at the first "
                    f"search and needs at least {nlist}, has {self._len}: add more first, lower "
                    "nlist, or use kind='auto'"
                )
            self._faiss = faiss_backend.build_ivf(
                rows, nlist, TRAIN_ROWS_PER_LIST * nlist, self.seed)
            self._nlist = nlist
            self._nprobe = min(nlist, self._nprobe_arg or default_nprobe(nlist))
        self._faiss_kind = kind
        return kind

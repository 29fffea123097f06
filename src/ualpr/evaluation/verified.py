"""Verification in the benchmark: a method's candidates on a set's own submaps, checked
geometrically before the protocol scores the answer (the `<method>+verify` rows).

The submaps are the benchmark's (ground removed, 4096 points), in metres again through their
scale: MulRan-style `.npy` exactly (km -> m), PointNetVLAD-style `.bin` by the crop radius they
were cut at (each was divided by its own largest coordinate, which is about that radius, so
their metres are approximate). Per query the method's top `k` and the database neighbours of its
first few (entries beside it in the database's order: the scans before and after, or the
submaps along the same run) are registered (`ualpr.verification`); the answer is re-ranked by
score and U = 1 - the verified top-1's score, the similarity-based U that of the method for the
verified top-1. Every pair is verified once per process (`VerifiedSet.pairs`), so methods that
propose the same candidates share the work.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ualpr.data.formats import read_submap
from ualpr.embeddings import Embeddings, Matches
from ualpr.errors import UalprError
from ualpr.verification import ScanGeometry, Verification, Verifier

MULRAN_TO_M = 1000.0  # MulRan-style .npy submaps are in kilometres


@dataclass
class VerifiedSet:
    """The geometry of a set's submaps (made on first use) and every verified pair, for one
    process's verified evaluations of that set."""

    root: Path
    paths: Sequence[str]
    verifier: Verifier
    crop_m: float = 25.0  # the radius `.bin` submaps were cut at
    geometries: dict[int, ScanGeometry] = field(default_factory=dict)
    pairs: dict[tuple[int, int], Verification] = field(default_factory=dict)
    seconds: float = 0.0  # time spent verifying (geometry and registration)
    checked: int = 0  # queries verified

    def metres(self, row: int) -> np.ndarray:
        """A submap's points in metres again, through its format's scale."""
        points = read_submap(self.root / self.paths[row])
        return points.xyz * (self.crop_m if points.network_scale else MULRAN_TO_M)

    def geometry(self, row: int) -> ScanGeometry:
        if row not in self.geometries:
            self.geometries[row] = self.verifier.geometry(self.metres(row))
        return self.geometries[row]

    def verify(self, query: int, candidates: Sequence[int],
               yaws: Sequence[Sequence[float]]) -> list[Verification]:
        start = time.perf_counter()
        out = []
        for c, y in zip(candidates, yaws, strict=True):
            key = (query, c)
            if key not in self.pairs:
                self.pairs[key] = self.verifier.verify_pair(self.geometry(query),
                                                            self.geometry(c), list(y))
            out.append(self.pairs[key])
        self.seconds += time.perf_counter() - start
        self.checked += 1
        return out

    @property
    def ms_per_query(self) -> float:
        return 1000.0 * self.seconds / self.checked if self.checked else math.nan


class VerifiedMatcher:
    """A protocol matcher: `base`'s answer, its candidates verified on `checked`'s submaps and
    re-ranked. Needs embeddings with row ids (`Embeddings.with_ids`) into `checked.paths`."""

    def __init__(self, base: object, checked: VerifiedSet, k: int = 10,
                 neighbours_of_top: int = 3, span: int = 2) -> None:
        self.base = base
        self.checked = checked
        self.k, self.neighbours_of_top, self.span = k, neighbours_of_top, span

    def __call__(self, query: Embeddings, database: Embeddings, k: int) -> Matches:
        if query.ids is None or database.ids is None:
            raise UalprError("verified matching needs embeddings with row ids (with_ids)")
        found = self.base(query, database, max(k, self.k))
        indices, scores = [], []
        unc = torch.empty(len(query), dtype=torch.float64)
        unc_sim = torch.empty(len(query), dtype=torch.float64)
        for i in range(len(query)):
            local, yaws = self._candidates(found, i, len(database))
            results = self.checked.verify(int(query.ids[i]), [int(database.ids[j])
                                                              for j in local], yaws)
            order = sorted(range(len(local)), key=lambda j: -results[j].score)
            ranked = [local[j] for j in order]
            verified = set(ranked)
            rest = [int(j) for j in found.indices[i].tolist() if int(j) not in verified]
            top = (ranked + rest)[:k]
            indices.append(top)
            scores.append([results[order[j]].score if j < len(order) else -math.inf
                           for j in range(len(top))])
            unc[i] = results[order[0]].uncertainty
            own = self.base(query.select([i]), database.select([top[0]]), 1)
            unc_sim[i] = float(own.similarity_uncertainty[0])
        width = max(len(t) for t in indices)
        idx = torch.full((len(query), width), -1, dtype=torch.long)
        sc = torch.full((len(query), width), -math.inf, dtype=torch.float64)
        for i, (t, s) in enumerate(zip(indices, scores, strict=True)):
            idx[i, : len(t)] = torch.tensor(t)
            sc[i, : len(s)] = torch.tensor(s, dtype=torch.float64)
        return Matches(idx, sc, unc, unc_sim)

    def _candidates(self, found: Matches, i: int, size: int,
                    ) -> tuple[list[int], list[list[float]]]:
        """The base's first `k` candidates of query i, then the database neighbours of its
        first few (positions into the database), each with its starting turn: the base's where
        it suggests one (Scan Context's shift; a neighbour takes its candidate's), else none."""
        first = [int(j) for j in found.indices[i, : self.k].tolist() if int(j) >= 0]
        turn = ({} if found.yaw is None else
                {int(j): float(y) for j, y in zip(found.indices[i].tolist(),
                                                  found.yaw[i].tolist())})
        out, yaws = list(first), [[turn.get(j, 0.0)] for j in first]
        for j in first[: self.neighbours_of_top]:
            for d in range(-self.span, self.span + 1):
                if 0 <= j + d < size and j + d not in out:
                    out.append(j + d)
                    yaws.append([turn.get(j, 0.0)])
        return out, yaws


def verification_ms(checked: VerifiedSet, queries: int = 10, candidates: int = 16,
                    seed: int = 0) -> float:
    """The median ms one query's verification costs on a set's submaps, as a deployment pays
    it: the query's geometry made, then `candidates` (the verified top-k and their neighbours)
    registered to it; the candidates' geometry is the map's, made when each entry joined it."""
    rng = np.random.default_rng(seed)
    n = len(checked.paths)
    times = []
    for q in rng.choice(n, min(queries, n), replace=False):
        others = rng.choice([i for i in range(n) if i != q], min(candidates, n - 1),
                            replace=False)
        maps = [checked.geometry(int(c)) for c in others]
        start = time.perf_counter()
        query = checked.verifier.geometry(checked.metres(int(q)))
        checked.verifier.verify(query, maps, [[0.0]] * len(maps))
        times.append(time.perf_counter() - start)
    return 1000.0 * float(np.median(times)) if times else math.nan


"""The two contracts between networks, methods and protocols: `Embeddings` in, `Matches` out."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    import numpy as np


@dataclass
class Embeddings:
    """Descriptors of N clouds from M members or stochastic passes (M = 1 for a single model).

    `mean` is (M, N, L); `variance`, for probabilistic methods, is (M, N, L) or None.
    `positions` (N, 2) northing/easting in metres and `place_radius_m` (the radius within which
    two entries are one place) are set by the protocols on *database* embeddings only, so that
    training-free scores (`ualpr.methods.scores`) can tell places apart; matchers that rank by
    descriptors alone ignore them. Query embeddings never carry positions (that is the answer).
    `ids` (N,), where set, say which cloud of a larger table each row is, through every
    `select`: a stage after matching that reads the clouds themselves (geometric verification)
    finds them by it.
    """

    mean: torch.Tensor
    variance: torch.Tensor | None = None
    positions: torch.Tensor | None = None
    place_radius_m: float | None = None
    ids: torch.Tensor | None = None

    def __post_init__(self) -> None:
        if self.mean.ndim == 2:
            self.mean = self.mean.unsqueeze(0)
        if self.variance is not None and self.variance.ndim == 2:
            self.variance = self.variance.unsqueeze(0)
        if self.mean.ndim != 3:
            raise ValueError(f"Embeddings.mean must be (M, N, L), got {tuple(self.mean.shape)}")
        if self.variance is not None and self.variance.shape != self.mean.shape:
            raise ValueError(f"variance {tuple(self.variance.shape)} does not match "
                             f"mean {tuple(self.mean.shape)}")
        if self.positions is not None:
            self.positions = torch.as_tensor(self.positions, dtype=torch.float64)
            if self.positions.shape != (self.mean.shape[1], 2):
                raise ValueError(f"positions must be (N, 2) = ({self.mean.shape[1]}, 2), "
                                 f"got {tuple(self.positions.shape)}")
        if self.ids is not None:
            self.ids = torch.as_tensor(self.ids, dtype=torch.long).reshape(-1)
            if len(self.ids) != self.mean.shape[1]:
                raise ValueError(f"ids must be ({self.mean.shape[1]},), got {len(self.ids)}")

    @property
    def num_members(self) -> int:
        return self.mean.shape[0]

    def __len__(self) -> int:
        return self.mean.shape[1]

    def select(self, index: torch.Tensor | list[int]) -> Embeddings:
        """The embeddings of a subset of the N clouds, in the order of `index`."""
        index = torch.as_tensor(index, dtype=torch.long, device=self.mean.device)
        var = None if self.variance is None else self.variance.index_select(1, index)
        pos = (None if self.positions is None
               else self.positions.index_select(0, index.to(self.positions.device)))
        ids = None if self.ids is None else self.ids.index_select(0, index.cpu())
        return Embeddings(self.mean.index_select(1, index), var, pos, self.place_radius_m, ids)

    def unpack(self, groups: int) -> Embeddings:
        """Single-member descriptors (1, N, G * L) that hold G descriptors side by side (a
        packed ensemble, a multi-head network) as G members (G, N, L), the shape the ensemble
        matcher compares member by member."""
        if self.num_members != 1 or self.mean.shape[-1] % groups:
            raise ValueError(f"expected (1, N, {groups} * L) descriptors, "
                             f"got {tuple(self.mean.shape)}")

        def split(x: torch.Tensor) -> torch.Tensor:
            return x[0].reshape(x.shape[1], groups, -1).permute(1, 0, 2).contiguous()

        var = None if self.variance is None else split(self.variance)
        return Embeddings(split(self.mean), var, self.positions, self.place_radius_m, self.ids)

    def with_positions(self, positions: torch.Tensor | np.ndarray, place_radius_m: float,
                       ) -> Embeddings:
        """The same descriptors as a database: where each entry is, and the place radius."""
        return Embeddings(self.mean, self.variance, torch.as_tensor(positions), place_radius_m,
                          self.ids)

    def with_ids(self, ids: torch.Tensor | np.ndarray | None = None) -> Embeddings:
        """The same descriptors with row ids (default 0..N-1), kept through `select`."""
        ids = torch.arange(len(self)) if ids is None else torch.as_tensor(ids)
        return Embeddings(self.mean, self.variance, self.positions, self.place_radius_m, ids)


@dataclass
class Matches:
    """Top-k retrieval for Nq queries.

    `indices` (Nq, k) into the database, best first; `scores` (Nq, k), higher is more similar;
    `uncertainty` (Nq,): the method's native uncertainty, higher means less sure;
    `similarity_uncertainty` (Nq,): minus the (mean) cosine similarity of the top-1, for every
    method; `yaw` (Nq, k), where the method knows it: the rotation about z (radians) of
    T_query_from_candidate each candidate suggests (Scan Context's best column shift), the
    starting guess of geometric verification.
    """

    indices: torch.Tensor
    scores: torch.Tensor
    uncertainty: torch.Tensor
    similarity_uncertainty: torch.Tensor
    yaw: torch.Tensor | None = None

"""Training-free uncertainty around a standard network: spread, margin, ratio, z-score.

One registered method per score (`standard+spread`, `standard+margin`, `standard+ratio`,
`standard+zscore`), so a benchmark config lists each as its own method and the report puts them
beside the trained ones. They rank exactly like Standard (cosine similarity, so their Recall@K is
Standard's) and differ only in the uncertainty, computed from the retrieval and the database
positions by `ualpr.methods.scores`; nothing is trained. Given several run folders (an
ensemble's members, or its parent folder) they rank by mean member cosine, like Ensemble.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import torch
from torch import nn

from ualpr.embeddings import Embeddings, Matches
from ualpr.errors import UalprError
from ualpr.methods.base import Method, NetworkFactory, TrainRequest, parse_options
from ualpr.methods.ensemble import member_runs
from ualpr.methods.runs import NoTrainOptions, load_network, train_network
from ualpr.methods.scores import SCORES, training_free_match


@dataclass
class TrainingFreeOptions:
    k: int = 10  # top-K of spread and zscore
    place_radius_m: float | None = None  # margin / ratio: None = the protocol's (25 m / 10 m)
    batch_size: int = 16

    def __post_init__(self) -> None:
        if self.k < 2:
            raise ValueError(f"k must be >= 2, got {self.k}")
        if self.place_radius_m is not None and self.place_radius_m <= 0:
            raise ValueError(f"place_radius_m must be > 0, got {self.place_radius_m}")


class TrainingFreeScore(Method):
    """A standard network (or members) ranked by cosine, U = one of `ualpr.methods.scores`."""

    score: ClassVar[str] = ""
    Options = TrainingFreeOptions
    TrainOptions = NoTrainOptions
    # The uncertainty reads the whole top-K / the second place, not just the top-1: the
    # in-session protocol must match each query against exactly its own database.

    def __init__(self, members: Sequence[nn.Module], *, k: int = 10,
                 place_radius_m: float | None = None, **kwargs: Any) -> None:
        super().__init__(members, **kwargs)
        if self.score not in SCORES:
            raise UalprError(f"{type(self).__name__}: unknown score {self.score!r}")
        self.k = k
        self.place_radius_m = place_radius_m

    def match(self, query: Embeddings, database: Embeddings, k: int) -> Matches:
        return training_free_match(query, database, k, self.score, top_k=self.k,
                                   place_radius_m=self.place_radius_m)

    @classmethod
    def train_cost(cls, train: Mapping[str, Any] | None, base_epochs: int) -> float:
        """Nothing: a benchmark gives it the baseline's network (`train_runs`' teacher)."""
        return 0.0

    @classmethod
    def from_runs(
        cls, runs: Sequence[Path], options: Mapping[str, Any] | None = None,
        device: str | torch.device = "cpu",
    ) -> TrainingFreeScore:
        opts = parse_options(TrainingFreeOptions, options, f"method {cls.name!r} options")
        paths = member_runs(runs)
        if not paths:
            raise UalprError(f"method {cls.name!r}: no run folder given")
        return cls([load_network(p) for p in paths], k=opts.k,
                   place_radius_m=opts.place_radius_m, batch_size=opts.batch_size,
                   device=device)

    @classmethod
    def from_descriptors(cls, options: Mapping[str, Any] | None = None) -> TrainingFreeScore:
        """The score of the file's descriptors (mean member cosine), positions from the set."""
        opts = parse_options(TrainingFreeOptions, options, f"method {cls.name!r} options")
        return cls([], k=opts.k, place_radius_m=opts.place_radius_m, matching_only=True)

    @classmethod
    def train_runs(cls, request: TrainRequest) -> list[Path]:
        """Nothing of its own to train: the teacher (a standard run) if given, else a network."""
        parse_options(NoTrainOptions, request.method_train, f"method {cls.name!r} train")
        if request.teacher is not None:
            return [Path(request.teacher)]
        return [train_network(request, request.out)]

    @classmethod
    def untrained(cls, make_network: NetworkFactory, size: int = 1) -> TrainingFreeScore:
        return cls([make_network(1000 * i) for i in range(max(size, 1))])


class StandardSpread(TrainingFreeScore):
    name = "standard+spread"
    title = "Standard + spread"
    score = "spread"


class StandardMargin(TrainingFreeScore):
    name = "standard+margin"
    title = "Standard + margin"
    score = "margin"


class StandardRatio(TrainingFreeScore):
    name = "standard+ratio"
    title = "Standard + ratio"
    score = "ratio"


class StandardZScore(TrainingFreeScore):
    name = "standard+zscore"
    title = "Standard + z-score"
    score = "zscore"

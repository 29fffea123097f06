"""Standard: one network, cosine ranking, U = -(top-1 cosine similarity).

The baseline every other method is measured against; its native and similarity-based
uncertainties are the same number.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from ualpr.embeddings import Embeddings, Matches
from ualpr.evaluation.retrieval import mean_cosine_match
from ualpr.methods.base import Method, NetworkFactory, TrainRequest, parse_options
from ualpr.methods.runs import NoTrainOptions, load_network, single_run, train_network


@dataclass
class StandardOptions:
    batch_size: int = 16


class Standard(Method):
    """A single place-recognition network ranked by cosine similarity."""

    name = "standard"
    title = "Standard"
    paper = True
    block_safe = True  # U reads the query and its top-1 alone
    Options = StandardOptions
    TrainOptions = NoTrainOptions
    role = "baseline"

    def match(self, query: Embeddings, database: Embeddings, k: int) -> Matches:
        return mean_cosine_match(query, database, k)

    @classmethod
    def from_runs(
        cls, runs: Sequence[Path], options: Mapping[str, Any] | None = None,
        device: str | torch.device = "cpu",
    ) -> Standard:
        opts = parse_options(StandardOptions, options, f"method {cls.name!r} options")
        return cls([load_network(single_run(cls.name, runs))], batch_size=opts.batch_size,
                   device=device)

    @classmethod
    def from_descriptors(cls, options: Mapping[str, Any] | None = None) -> Standard:
        parse_options(StandardOptions, options, f"method {cls.name!r} options")
        return cls([], matching_only=True)

    @classmethod
    def train_runs(cls, request: TrainRequest) -> list[Path]:
        parse_options(NoTrainOptions, request.method_train, f"method {cls.name!r} train")
        return [train_network(request, request.out)]

    @classmethod
    def untrained(cls, make_network: NetworkFactory, size: int = 1) -> Standard:
        return cls([make_network(0)])

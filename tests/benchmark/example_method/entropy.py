"""An example of a method of one's own: one file and one config (`entropy.yaml`), nothing else.

`standard+entropy` ranks like Standard and takes as its uncertainty the entropy of a softmax
over the top-K cosine similarities: a query whose best matches are all alike is uncertain.
Nothing is trained; it reuses the Standard network (its teacher), as the training-free scores do.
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
from ualpr.methods.runs import NoTrainOptions, load_network, single_run


@dataclass
class EntropyOptions:
    k: int = 10
    temperature: float = 0.02


class StandardEntropy(Method):
    name = "standard+entropy"
    Options = EntropyOptions
    TrainOptions = NoTrainOptions

    def __init__(self, members: Sequence[torch.nn.Module], *, k: int = 10,
                 temperature: float = 0.02, **kwargs: Any) -> None:
        super().__init__(members, **kwargs)
        self.k, self.temperature = k, temperature

    def match(self, query: Embeddings, database: Embeddings, k: int) -> Matches:
        found = mean_cosine_match(query, database, max(k, self.k))
        top = found.scores[:, : self.k].double()
        p = torch.softmax(top / self.temperature, dim=1)
        entropy = -(p * torch.log(p.clamp_min(1e-300))).sum(dim=1)
        return Matches(found.indices[:, :k], found.scores[:, :k], entropy,
                       found.similarity_uncertainty)

    @classmethod
    def from_runs(cls, runs: Sequence[Path], options: Mapping[str, Any] | None = None,
                  device: str | torch.device = "cpu") -> StandardEntropy:
        opts = parse_options(EntropyOptions, options, f"method {cls.name!r} options")
        return cls([load_network(single_run(cls.name, runs))], k=opts.k,
                   temperature=opts.temperature, device=device)

    @classmethod
    def train_runs(cls, request: TrainRequest) -> list[Path]:
        return [Path(request.teacher)]  # nothing of its own: the Standard run

    @classmethod
    def untrained(cls, make_network: NetworkFactory, size: int = 1) -> StandardEntropy:
        return cls([make_network(0)])

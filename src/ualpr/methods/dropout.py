"""MC Dropout: a network trained with dropout, run M times at test time with dropout on.

Only the dropout modules are stochastic during the passes; batch norm stays in eval mode with
its running statistics (`embedding.mc_dropout`). The M passes share one quantisation and kernel
maps per batch. Ranking is by the mean over passes of the cosine similarity; U is -(mean top-1
similarity) (the paper's) or the variance over passes of that similarity.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from ualpr.embeddings import Embeddings, Matches
from ualpr.errors import ConfigError
from ualpr.evaluation.retrieval import mean_cosine_match
from ualpr.methods.agreement import AgreementOptions, checked_uncertainty
from ualpr.methods.base import Method, NetworkFactory, TrainRequest, parse_options
from ualpr.methods.embedding import _DROPOUT_TYPES
from ualpr.methods.runs import load_network, single_run, train_network


@dataclass
class DropoutOptions(AgreementOptions):
    passes: int = 5
    seed: int = 0
    batch_size: int = 16

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.passes < 1:
            raise ValueError(f"passes must be >= 1, got {self.passes}")


@dataclass
class DropoutTrainOptions:
    p: float = 0.5  # the paper's rate, after the stride-8 lateral 1x1 convolution

    def __post_init__(self) -> None:
        if not 0.0 < self.p < 1.0:
            raise ValueError(f"dropout p must be in (0, 1), got {self.p}")


def dropout_modules(net: nn.Module) -> list[nn.Module]:
    """The dropout modules of a network that actually drop something (p > 0)."""
    return [m for m in net.modules() if isinstance(m, _DROPOUT_TYPES) and m.p > 0]


class MCDropout(Method):
    """M stochastic passes of one dropout network."""

    name = "dropout"
    title = "MC Dropout"
    paper = True
    block_safe = True  # U reads the query and its top-1 alone
    Options = DropoutOptions
    TrainOptions = DropoutTrainOptions

    def __init__(self, members: Sequence[nn.Module], *, uncertainty: str = "similarity",
                 **kwargs: Any) -> None:
        super().__init__(members, **kwargs)
        for net in self.members:
            if not dropout_modules(net):
                raise ConfigError("MC Dropout needs a network trained with dropout (p > 0); "
                                  "train one with `ualpr train --method dropout`")
        count = self.passes if self.members else None
        self.uncertainty = checked_uncertainty("dropout", uncertainty, count, "passes")

    @property
    def stochastic(self) -> bool:
        return True

    def match(self, query: Embeddings, database: Embeddings, k: int) -> Matches:
        return mean_cosine_match(query, database, k, uncertainty=self.uncertainty)

    @classmethod
    def from_runs(
        cls, runs: Sequence[Path], options: Mapping[str, Any] | None = None,
        device: str | torch.device = "cpu",
    ) -> MCDropout:
        opts = parse_options(DropoutOptions, options, f"method {cls.name!r} options")
        return cls([load_network(single_run(cls.name, runs))], passes=opts.passes,
                   seed=opts.seed, batch_size=opts.batch_size, uncertainty=opts.uncertainty,
                   device=device)

    @classmethod
    def from_descriptors(cls, options: Mapping[str, Any] | None = None) -> MCDropout:
        """Mean cosine over the file's M passes per cloud."""
        opts = parse_options(DropoutOptions, options, f"method {cls.name!r} options")
        return cls([], uncertainty=opts.uncertainty, matching_only=True)

    @classmethod
    def train_runs(cls, request: TrainRequest) -> list[Path]:
        opts = parse_options(DropoutTrainOptions, request.method_train,
                             f"method {cls.name!r} train")
        return [train_network(request, request.out,
                              model_overrides={"dropout": opts.p})]

    @classmethod
    def size(cls, options: Mapping[str, Any] | None, train: Mapping[str, Any] | None) -> int:
        return parse_options(DropoutOptions, options, f"method {cls.name!r} options").passes

    @classmethod
    def untrained(cls, make_network: NetworkFactory, size: int = 5) -> MCDropout:
        return cls([make_network(0, dropout=DropoutTrainOptions().p)], passes=size)

"""Packed ensemble: M narrow, independent members inside one network, one pass per query.

Deep Ensembles run M networks; a packed ensemble (`ualpr.models.packed`) puts M members of
1/M the width into the layers of one network of Standard's size, by block-diagonal weights.
Every member is trained with its own triplet loss on its own part of the descriptor, from its
own initial weights, so the members are as independent as an ensemble's, yet a query costs one
network: one quantisation, one set of kernel maps and one call per layer. It is matched exactly
as Ensembles are (mean member cosine; U = -(top-1 mean similarity) or the variance over members
of the top-1 similarity). Needs a network that can be packed (MinkLoc3D: `groups`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from ualpr.embeddings import Embeddings, Matches
from ualpr.errors import UalprError
from ualpr.evaluation.retrieval import mean_cosine_match
from ualpr.methods.agreement import AgreementOptions, checked_uncertainty
from ualpr.methods.base import Method, NetworkFactory, TrainRequest, parse_options
from ualpr.methods.runs import load_network, single_run, train_network


@dataclass
class PackedOptions(AgreementOptions):
    batch_size: int = 16


@dataclass
class PackedTrainOptions:
    members: int = 4  # must divide the network's planes and output_dim
    # The packed network's total width, if not the base network's: wider than Standard buys
    # stronger members for more compute (MinkLoc3D: planes (48, 96, 96), output_dim 384 gives
    # 4 members of 12-24-24 channels and 96-d descriptors).
    planes: list[int] | None = None
    output_dim: int | None = None

    def __post_init__(self) -> None:
        if self.members < 1:
            raise ValueError(f"members must be >= 1, got {self.members}")
        widths = [*(self.planes or []), *([self.output_dim] if self.output_dim else [])]
        if any(w % self.members for w in widths):
            raise ValueError(f"planes and output_dim must be multiples of members "
                             f"({self.members}), got {self.planes} and {self.output_dim}")


class PackedEnsemble(Method):
    """One packed network; its M member descriptors matched as an ensemble's."""

    name = "packed"
    title = "Packed"
    block_safe = True  # U reads the query and its top-1 alone
    Options = PackedOptions
    TrainOptions = PackedTrainOptions

    def __init__(self, members: Sequence[nn.Module], *, uncertainty: str = "similarity",
                 **kwargs: Any) -> None:
        super().__init__(members, **kwargs)
        self.groups = int(getattr(self.members[0], "descriptor_groups", 1))
        self.uncertainty = checked_uncertainty("packed", uncertainty, self.groups)

    def match(self, query: Embeddings, database: Embeddings, k: int) -> Matches:
        return mean_cosine_match(query.unpack(self.groups), database.unpack(self.groups), k,
                                 uncertainty=self.uncertainty)

    @classmethod
    def from_runs(
        cls, runs: Sequence[Path], options: Mapping[str, Any] | None = None,
        device: str | torch.device = "cpu",
    ) -> PackedEnsemble:
        opts = parse_options(PackedOptions, options, f"method {cls.name!r} options")
        run = single_run(cls.name, runs)
        net = load_network(run)
        if getattr(net, "descriptor_groups", 1) < 2:
            raise UalprError(f"{run}: not a packed network (model kwarg groups < 2); train one "
                             "with `ualpr train --method packed`")
        return cls([net], uncertainty=opts.uncertainty, batch_size=opts.batch_size,
                   device=device)

    @classmethod
    def train_runs(cls, request: TrainRequest) -> list[Path]:
        overrides = cls.network_overrides(request.method_train)
        return [train_network(request, request.out, model_overrides=overrides,
                              loss_overrides={"members": overrides["groups"]})]

    @classmethod
    def network_overrides(cls, train: Mapping[str, Any] | None) -> dict[str, Any]:
        opts = parse_options(PackedTrainOptions, train, f"method {cls.name!r} train")
        overrides: dict[str, Any] = {"groups": opts.members}
        if opts.planes is not None:
            overrides["planes"] = list(opts.planes)
        if opts.output_dim is not None:
            overrides["output_dim"] = opts.output_dim
        return overrides

    @classmethod
    def size(cls, options: Mapping[str, Any] | None, train: Mapping[str, Any] | None) -> int:
        """The number of members (all in one network pass)."""
        return parse_options(PackedTrainOptions, train, f"method {cls.name!r} train").members

    @classmethod
    def untrained(cls, make_network: NetworkFactory, size: int = 4) -> PackedEnsemble:
        return cls([make_network(0, groups=size)])

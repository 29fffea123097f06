"""Deep Ensembles: M independently trained networks, mean cosine ranking.

Members differ in their seed, hence in initial weights and in the order the training data is
drawn. Each member is its own run folder (`<out>/member_<i>`), trained and resumed on its own
(`ualpr train --method ensemble --member i`), so a cluster can train them as separate jobs. At
test time the members share one quantisation and kernel maps per batch.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import torch
from torch import nn

from ualpr.embeddings import Embeddings, Matches
from ualpr.errors import ConfigError, UalprError
from ualpr.evaluation.retrieval import mean_cosine_match
from ualpr.methods.agreement import AgreementOptions, checked_uncertainty
from ualpr.methods.base import Method, NetworkFactory, TrainRequest, parse_options
from ualpr.methods.runs import load_network, train_network

SEED_STRIDE = 1000  # member i trains with seed + 1000 i: far apart, and readable in logs


@dataclass
class EnsembleOptions(AgreementOptions):
    batch_size: int = 16


@dataclass
class EnsembleTrainOptions:
    members: int = 5

    def __post_init__(self) -> None:
        if self.members < 1:
            raise ValueError(f"members must be >= 1, got {self.members}")


def member_dir(out: Path, index: int) -> Path:
    return Path(out) / f"member_{index}"


def member_runs(runs: Sequence[Path]) -> list[Path]:
    """Run folders as given, where a folder holding `member_<i>` folders stands for all of them."""
    found: list[Path] = []
    for run in map(Path, runs):
        members = sorted(run.glob("member_*"), key=lambda p: (len(p.name), p.name))
        members = [m for m in members if m.is_dir()]
        found.extend(members or [run])
    return found


def ensemble_runs(runs: Sequence[Path]) -> list[Path]:
    """The member runs of an ensemble: `member_runs`, refusing one network given alone (a
    standard run would evaluate as a "one-member ensemble", Standard under another name); a
    single member chosen by name (`.../member_0`, the size ablation's M = 1) is allowed."""
    paths = member_runs(runs)
    if not paths:
        raise UalprError("ensemble: no member run folders given")
    if len(paths) == 1 and not re.fullmatch(r"member_\d+", paths[0].name):
        raise UalprError(f"{paths[0]}: one network, not an ensemble (no member_* folders in "
                         "it); give the folder `ualpr train --method ensemble` wrote, or two or "
                         "more runs as its members")
    return paths


class Ensemble(Method):
    """M networks, one pass each."""

    name = "ensemble"
    title = "Ensemble"
    paper = True
    block_safe = True  # U reads the query and its top-1 alone
    Options = EnsembleOptions
    TrainOptions = EnsembleTrainOptions
    role = "reference"
    # Member 0 trains with the base seed and config: it is the Standard network, and a
    # benchmark that trains both links it instead of training it twice.
    baseline_subrun: ClassVar[str | None] = "member_0"

    def __init__(self, members: Sequence[nn.Module], *, uncertainty: str = "similarity",
                 **kwargs: Any) -> None:
        super().__init__(members, **kwargs)
        count = len(self.members) if self.members else None
        self.uncertainty = checked_uncertainty("ensemble", uncertainty, count)

    def match(self, query: Embeddings, database: Embeddings, k: int) -> Matches:
        return mean_cosine_match(query, database, k, uncertainty=self.uncertainty)

    @classmethod
    def from_runs(
        cls, runs: Sequence[Path], options: Mapping[str, Any] | None = None,
        device: str | torch.device = "cpu",
    ) -> Ensemble:
        opts = parse_options(EnsembleOptions, options, f"method {cls.name!r} options")
        paths = ensemble_runs(runs)
        return cls([load_network(p) for p in paths], uncertainty=opts.uncertainty,
                   batch_size=opts.batch_size, device=device)

    @classmethod
    def from_descriptors(cls, options: Mapping[str, Any] | None = None) -> Ensemble:
        """Mean member cosine over the file's M descriptors per cloud."""
        opts = parse_options(EnsembleOptions, options, f"method {cls.name!r} options")
        return cls([], uncertainty=opts.uncertainty, matching_only=True)

    @classmethod
    def member_subset(cls, runs: Sequence[Path], size: int) -> list[Path]:
        members = member_runs(runs)
        if not 1 <= size <= len(members):
            raise UalprError(f"ensemble: {size} members asked for, {len(members)} trained")
        return members[:size]

    @classmethod
    def train_runs(cls, request: TrainRequest) -> list[Path]:
        opts = parse_options(EnsembleTrainOptions, request.method_train,
                             f"method {cls.name!r} train")
        if request.member is not None and not 0 <= request.member < opts.members:
            raise ConfigError(f"--member {request.member} is outside 0..{opts.members - 1}")
        todo = range(opts.members) if request.member is None else [request.member]
        return [train_network(request, member_dir(request.out, i), seed_offset=SEED_STRIDE * i)
                for i in todo]

    @classmethod
    def size(cls, options: Mapping[str, Any] | None, train: Mapping[str, Any] | None) -> int:
        return parse_options(EnsembleTrainOptions, train, f"method {cls.name!r} train").members

    @classmethod
    def train_cost(cls, train: Mapping[str, Any] | None, base_epochs: int) -> float:
        """Its members but the first, the baseline's own network (`baseline_subrun`)."""
        return float((cls.size(None, train) - 1) * base_epochs)

    @classmethod
    def untrained(cls, make_network: NetworkFactory, size: int = 5) -> Ensemble:
        return cls([make_network(SEED_STRIDE * i) for i in range(size)])

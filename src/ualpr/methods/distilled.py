"""Distilled ensemble: one network with M light heads that learns a trained Deep Ensemble.

The paper's best method, Ensembles, runs M networks per query. Its ranking is the mean cosine
similarity over members, which is the cosine similarity of the concatenation of the members'
unit descriptors (scaled by 1/sqrt(M)). This method learns that concatenation in one pass: a
student (a copy of member 0, fine-tuned) followed by M residual heads
`h_m(d) = d + W2_m relu(W1_m d)`, head m trained to point where member m points on the same
(augmented) training clouds:

    loss = mean over heads m and clouds x of  1 - cos(h_m(student(x)), member_m(x))

`W2_m` starts at zero, so before training every head is member 0 and the method is Standard.
At test time it is matched exactly as the ensemble is (mean cosine over heads; U = -(top-1 mean
similarity), or the variance over heads of the top-1 similarity), at the cost of one network
plus M small matrix products and a M times wider database.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ualpr.embeddings import Embeddings, Matches
from ualpr.errors import ConfigError, DataFormatError, UalprError
from ualpr.evaluation.retrieval import mean_cosine_match
from ualpr.methods.agreement import AgreementOptions, checked_uncertainty
from ualpr.methods.base import Method, NetworkFactory, TrainRequest, parse_options
from ualpr.methods.embedding import module_fingerprint, prepare_signature
from ualpr.methods.heads import OnDescriptor, descriptor_dim
from ualpr.methods.runs import (
    STUDENT_WEIGHTS,
    TrainingClouds,
    find_training_set,
    linked_run,
    load_network,
    load_run_weights,
    read_method_json,
    refuse_to_overwrite,
    single_run,
    train_method_run,
)
from ualpr.training.distributed import DistContext, gather, gather_with_grad
from ualpr.training.loop import Objective, Schedule


class ResidualHead(nn.Module):
    """d + W2 relu(W1 d): the identity until trained (W2 starts at zero)."""

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.inner = nn.Linear(dim, hidden)
        self.outer = nn.Linear(hidden, dim)
        nn.init.zeros_(self.outer.weight)
        nn.init.zeros_(self.outer.bias)

    def forward(self, d: torch.Tensor) -> torch.Tensor:
        return d + self.outer(torch.relu(self.inner(d)))


class MultiHeadNetwork(OnDescriptor):
    """A network and M heads: `forward(clouds) -> (B, M * L)`, the heads' unit descriptors
    side by side, scaled by 1/sqrt(M), so cosine similarity of two outputs is the mean
    cosine similarity over heads (and the output is a unit vector, like an ensemble's)."""

    def __init__(self, net: nn.Module, dim: int, heads: int = 5, hidden: int = 256) -> None:
        super().__init__(net)
        if heads < 1:
            raise ValueError(f"heads must be >= 1, got {heads}")
        self.heads = nn.ModuleList(ResidualHead(dim, hidden) for _ in range(heads))

    @property
    def num_heads(self) -> int:
        return len(self.heads)

    def per_head(self, d: torch.Tensor) -> torch.Tensor:
        """(M, B, L) unit descriptors of the heads from the network's descriptors (B, L)."""
        return F.normalize(torch.stack([h(d) for h in self.heads]), dim=-1)

    def forward(self, clouds: Any, *, prepared: bool = False,
                per_head: bool = False) -> torch.Tensor:
        """The (B, M * L) descriptors of `clouds`, or with `per_head` the heads' (M, B, L) unit
        descriptors; `prepared`: `clouds` is what the network's `prepare` made of them.
        Training asks for the heads in this one call, the forward DDP sees, so that the
        network and every head are in it."""
        d = self.net.forward_prepared(clouds) if prepared else self.net(clouds)
        return self.per_head(d) if per_head else self.from_descriptor(d)

    def from_descriptor(self, d: torch.Tensor) -> torch.Tensor:
        heads = self.per_head(d)
        return heads.permute(1, 0, 2).reshape(d.shape[0], -1) / self.num_heads ** 0.5


def distillation_loss(heads: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Mean over heads and clouds of 1 - cos(head, target); both (M, B, L)."""
    return (1 - F.cosine_similarity(heads, targets, dim=-1)).mean()


class DistillationLoss(nn.Module):
    """`distillation_loss` as a loss module: `(heads, targets) -> (loss, stats)`."""

    def forward(self, heads: torch.Tensor,
                targets: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        loss = distillation_loss(heads, targets)
        return loss, {"loss": float(loss.detach())}


class DistilledObjective(Objective):
    """Head m of the student (the trained module, a `MultiHeadNetwork` whose network is a copy
    of member 0) learns where member m points, on the members' augmented training clouds (one
    quantisation and one set of kernel maps for all where the networks share them)."""

    def __init__(self, members: Sequence[nn.Module], clouds: TrainingClouds,
                 opts: DistilledTrainOptions, ctx: DistContext) -> None:
        super().__init__(ctx)
        self.members = list(members)
        self.clouds, self.opts = clouds, opts
        first = prepare_signature(self.members[0])  # the student's too: its network is a copy
        self.shared = first is not None and all(
            prepare_signature(m) == first for m in self.members)
        self.loss_fn = DistillationLoss()

    def param_groups(self, module: nn.Module, lr: float) -> list[dict[str, Any]]:
        groups = [{"params": list(module.heads.parameters()), "lr": self.opts.lr}]
        if self.opts.backbone_lr > 0:
            groups.append({"params": list(module.net.parameters()), "lr": self.opts.backbone_lr})
        return groups

    def train_mode(self, module: nn.Module) -> None:
        module.train()
        module.net.train(self.opts.backbone_lr > 0)  # frozen: keeps its batch statistics

    def batches(self, epoch: int) -> list[np.ndarray]:
        return self.clouds.batches(epoch)

    def loss(self, module: nn.Module, batch: np.ndarray, epoch: int,
             step: int) -> tuple[torch.Tensor, dict[str, float]]:
        clouds = self.clouds.clouds(batch, epoch, step)
        x = self.members[0].prepare(clouds) if self.shared else None
        with torch.no_grad():
            targets = torch.stack([m(clouds) if x is None else m.forward_prepared(x)
                                   for m in self.members])
        heads = (module(clouds, per_head=True) if x is None
                 else module(x, prepared=True, per_head=True))
        return self.loss_fn(gather_with_grad(heads, self.ctx, dim=1),
                            gather(targets, self.ctx, dim=1))


@dataclass
class DistilledOptions(AgreementOptions):
    batch_size: int = 16


@dataclass
class DistilledTrainOptions:
    heads: int = 5  # head m learns member m: at most the teacher ensemble's members
    epochs: int = 8
    batch_size: int = 16
    lr: float = 1e-3          # the heads
    backbone_lr: float = 1e-4  # the student network (0 keeps member 0 frozen)
    hidden: int = 256
    weight_decay: float = 0.0
    augment: bool = True  # the teacher run's augmentation, the same clouds to members and student

    def __post_init__(self) -> None:
        if self.heads < 1 or self.epochs < 0 or self.batch_size < 2 or self.hidden < 1:
            raise ValueError("heads must be >= 1, epochs >= 0, batch_size >= 2 and hidden >= 1")


class DistilledEnsemble(Method):
    """One network with M heads, matched as the ensemble it learned."""

    name = "distilled"
    title = "Distilled"
    block_safe = True  # U reads the query and its top-1 alone
    Options = DistilledOptions
    TrainOptions = DistilledTrainOptions
    teacher_method: ClassVar[str] = "ensemble"

    def __init__(self, members: Sequence[nn.Module], *, uncertainty: str = "similarity",
                 **kwargs: Any) -> None:
        super().__init__(members, **kwargs)
        self.heads = int(getattr(self.members[0], "num_heads", 1))
        self.uncertainty = checked_uncertainty("distilled", uncertainty, self.heads, "heads")

    def match(self, query: Embeddings, database: Embeddings, k: int) -> Matches:
        if self.uncertainty == "similarity":  # the concatenation's cosine is the heads' mean
            return mean_cosine_match(query, database, k)
        return mean_cosine_match(query.unpack(self.heads), database.unpack(self.heads), k,
                                 uncertainty=self.uncertainty)

    @classmethod
    def from_runs(
        cls, runs: Sequence[Path], options: Mapping[str, Any] | None = None,
        device: str | torch.device = "cpu",
    ) -> DistilledEnsemble:
        opts = parse_options(DistilledOptions, options, f"method {cls.name!r} options")
        return cls([load_student(single_run(cls.name, runs))], uncertainty=opts.uncertainty,
                   batch_size=opts.batch_size, device=device)

    @classmethod
    def size(cls, options: Mapping[str, Any] | None, train: Mapping[str, Any] | None) -> int:
        """The number of heads (one network runs per query; the matcher compares M heads)."""
        return parse_options(DistilledTrainOptions, train, f"method {cls.name!r} train").heads

    @classmethod
    def untrained(cls, make_network: NetworkFactory, size: int = 5) -> DistilledEnsemble:
        net = make_network(0)
        return cls([MultiHeadNetwork(net, descriptor_dim(net), max(size, 1)).eval()])

    @classmethod
    def train_runs(cls, request: TrainRequest) -> list[Path]:
        opts = parse_options(DistilledTrainOptions, request.method_train,
                             f"method {cls.name!r} train")
        if request.teacher is None:
            raise ConfigError("the distilled ensemble learns a trained ensemble: pass "
                              "--teacher ENSEMBLE_RUN (the folder holding member_0, member_1, ...)")
        train_distilled(request, opts)
        return [request.out]


def _teacher_members(teacher: Path, heads: int) -> list[Path]:
    """The first `heads` member runs of the teacher ensemble."""
    from ualpr.methods.ensemble import member_runs

    members = member_runs([teacher])
    if members == [teacher]:
        raise UalprError(f"{teacher}: not an ensemble run (no member_<i> folders); the distilled "
                         "ensemble learns from `ualpr train --method ensemble`'s output")
    if len(members) < heads:
        raise ConfigError(f"{teacher}: {len(members)} ensemble members, fewer than the "
                          f"{heads} heads asked for (train: heads)")
    return [m.resolve() for m in members[:heads]]


def load_student(run: Path) -> MultiHeadNetwork:
    """The trained student of a distilled run (its architecture from the teacher's member 0)."""
    record = read_method_json(run, "distilled", {"members": list, "dim": int, "heads": int,
                                                  "train": dict})
    if not record.get("complete"):
        raise UalprError(f"{run}: distillation has not finished; re-run it with --resume")
    hidden = record["train"].get("hidden")
    if not (record["members"] and isinstance(record["members"][0], str)
            and type(hidden) is int and hidden > 0):
        raise DataFormatError(f"{Path(run) / 'method.json'}: 'members' or 'train.hidden' is "
                              "not what a distilled run records")
    net = load_network(linked_run(run, record["members"][0]))
    return load_run_weights(run, MultiHeadNetwork(net, record["dim"], record["heads"], hidden),
                            "student weights", STUDENT_WEIGHTS)


def train_distilled(request: TrainRequest, opts: DistilledTrainOptions) -> None:
    """Fit the student's heads to the frozen members on the teacher's training clouds, through
    the one training loop (resumable per epoch, deterministic for a seed)."""
    from ualpr.data.clouds import CloudDataset
    from ualpr.training import load_config
    from ualpr.training.augmentation import TrainAugmentation
    from ualpr.training.checkpoints import CONFIG_NAME
    from ualpr.training.distributed import init_distributed

    out = Path(request.out)
    refuse_to_overwrite(out, request.resume)
    member_paths = _teacher_members(Path(request.teacher), opts.heads)
    out.mkdir(parents=True, exist_ok=True)
    ctx = init_distributed(request.device or "auto")
    seed = request.seed or 0
    members = [load_network(p).to(ctx.device).eval() for p in member_paths]
    for m in members:
        m.requires_grad_(False)
    augment = TrainAugmentation(load_config(member_paths[0] / CONFIG_NAME).augmentation, seed)
    if not opts.augment:
        augment.cfg = augment.cfg.model_copy(update={"enabled": False})
    dataset = CloudDataset(find_training_set(request.data, member_paths[0]), cache=True)
    torch.manual_seed(seed)
    dim = descriptor_dim(members[0])
    student = MultiHeadNetwork(copy.deepcopy(members[0]), dim, len(members), opts.hidden)
    student.to(ctx.device).requires_grad_(True)
    if opts.backbone_lr <= 0:
        student.net.requires_grad_(False)
    objective = DistilledObjective(members, TrainingClouds(
        dataset, opts.batch_size, seed, augment, ctx), opts, ctx)
    record = {"method": "distilled", "teacher": str(Path(request.teacher).resolve()),
              "members": [str(p) for p in member_paths],
              "member_fingerprints": [module_fingerprint(m) for m in members],
              "dim": dim, "heads": len(members), "train": asdict(opts), "seed": seed}
    train_method_run(out, student, objective, Schedule(opts.epochs, opts.lr, opts.weight_decay),
                     record, seed=seed, resume=request.resume, progress=request.progress,
                     desc="distil epoch")

"""STUN (self-teaching uncertainty): a student learns the teacher's descriptor and a variance.

The student is the standard network plus a head sigmoid(Linear(L, L)) on its pooled descriptor,
initialised from a trained teacher that stays frozen. The loss per cloud is
sum_d [ (t_d - s_d)^2 / (2 var_d + 1e-6) + 1/2 log var_d ], averaged over the batch: the student
is allowed a large variance exactly where it cannot follow the teacher. Ranking is by cosine
similarity of the student's descriptor; U = the mean variance of the query. Paper settings: Adam,
lr 1e-5, 60 epochs.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ualpr.embeddings import Embeddings, Matches
from ualpr.errors import ConfigError, UalprError
from ualpr.evaluation.retrieval import cosine_topk
from ualpr.methods.base import Method, NetworkFactory, TrainRequest, parse_options
from ualpr.methods.embedding import module_fingerprint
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


class STUNStudent(OnDescriptor):
    """The network plus a sigmoid variance head: `forward(clouds) -> (descriptor, variance)`.

    `normalized_head`: the head sees the unit-length descriptor. A GeM descriptor is
    non-negative, so a head on the raw descriptor can lower every variance at once by making
    its weights negative, and its variance then follows the descriptor's norm; on the unit
    descriptor the overall level is the bias's, and the weights must find the directions
    where the student misses the teacher.
    """

    def __init__(self, net: nn.Module, dim: int = 256, normalized_head: bool = False) -> None:
        super().__init__(net)
        self.head = nn.Linear(dim, dim)
        self.normalized_head = normalized_head

    def from_descriptor(self, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = F.normalize(d, dim=-1) if self.normalized_head else d
        return d, torch.sigmoid(self.head(x))


def stun_loss(teacher: torch.Tensor, student: torch.Tensor, var: torch.Tensor) -> torch.Tensor:
    """sum_d (t - s)^2 / (2 var + 1e-6) + 0.5 log var, averaged over the batch."""
    per_dim = (teacher - student) ** 2 / (2 * var + 1e-6) + 0.5 * torch.log(var)
    return per_dim.sum(-1).mean()


class STUNLoss(nn.Module):
    """`stun_loss` as a loss module: `(teacher, student, variance) -> (loss, stats)`."""

    def forward(self, teacher: torch.Tensor, student: torch.Tensor,
                var: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        loss = stun_loss(teacher, student, var)
        return loss, {"loss": float(loss.detach()),
                      "teacher_distance": float(((teacher - student.detach()) ** 2).sum(-1).mean()),
                      "variance": float(var.detach().mean())}


class STUNObjective(Objective):
    """The student (the trained module, a `STUNStudent`) learns the frozen teacher's
    descriptor and a variance, on the teacher's augmented training clouds."""

    def __init__(self, teacher: nn.Module, clouds: TrainingClouds, ctx: DistContext) -> None:
        super().__init__(ctx)
        self.teacher = teacher
        self.clouds = clouds
        self.loss_fn = STUNLoss()

    def batches(self, epoch: int) -> list[np.ndarray]:
        return self.clouds.batches(epoch)

    def loss(self, module: nn.Module, batch: np.ndarray, epoch: int,
             step: int) -> tuple[torch.Tensor, dict[str, float]]:
        clouds = self.clouds.clouds(batch, epoch, step)
        with torch.no_grad():
            t = self.teacher(clouds)
        mu, var = module(clouds)
        return self.loss_fn(gather(t, self.ctx), gather_with_grad(mu, self.ctx),
                            gather_with_grad(var, self.ctx))


@dataclass
class STUNOptions:
    batch_size: int = 16

    def __post_init__(self) -> None:
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")


@dataclass
class STUNTrainOptions:
    """The paper's settings by default. `init`: the student starts as the teacher ('teacher',
    the released code) or from fresh weights ('scratch', the STUN paper's self-teaching);
    `normalized_head`: the variance head sees the unit descriptor (see `STUNStudent`)."""

    lr: float = 1e-5
    epochs: int = 60
    batch_size: int = 32
    weight_decay: float = 0.0
    augment: bool = True  # the teacher run's augmentation, the same clouds to teacher and student
    init: Literal["teacher", "scratch"] = "teacher"
    normalized_head: bool = False

    def __post_init__(self) -> None:
        if self.init not in ("teacher", "scratch"):
            raise ValueError(f"init must be 'teacher' or 'scratch', got {self.init!r}")
        if self.epochs < 1 or self.batch_size < 2 or not self.lr > 0:
            raise ValueError("epochs must be >= 1, batch_size >= 2 and lr > 0")


class STUN(Method):
    """Cosine ranking of the student's descriptor; U = mean query variance."""

    name = "stun"
    title = "STUN"
    paper = True
    block_safe = True  # U reads the query and its top-1 alone
    Options = STUNOptions
    TrainOptions = STUNTrainOptions
    descriptor_arrays = ("variance",)

    def match(self, query: Embeddings, database: Embeddings, k: int) -> Matches:
        if query.variance is None:
            raise ValueError("STUN matching needs query embeddings with a variance")
        indices, scores = cosine_topk(query.mean, database.mean, k)
        return Matches(indices=indices, scores=scores,
                       uncertainty=query.variance.mean(dim=(0, 2)),
                       similarity_uncertainty=-scores[:, 0])

    @classmethod
    def from_runs(
        cls, runs: Sequence[Path], options: Mapping[str, Any] | None = None,
        device: str | torch.device = "cpu",
    ) -> STUN:
        opts = parse_options(STUNOptions, options, f"method {cls.name!r} options")
        return cls([load_student(single_run(cls.name, runs))], batch_size=opts.batch_size,
                   device=device)

    @classmethod
    def from_descriptors(cls, options: Mapping[str, Any] | None = None) -> STUN:
        """Cosine ranking of the file's descriptors; U = the query's mean variance."""
        parse_options(STUNOptions, options, f"method {cls.name!r} options")
        return cls([], matching_only=True)

    @classmethod
    def untrained(cls, make_network: NetworkFactory, size: int = 1) -> STUN:
        net = make_network(0)
        return cls([STUNStudent(net, descriptor_dim(net))])

    @classmethod
    def train_runs(cls, request: TrainRequest) -> list[Path]:
        opts = parse_options(STUNTrainOptions, request.method_train,
                             f"method {cls.name!r} train")
        if request.teacher is None:
            raise ConfigError("STUN starts its student from a trained standard network: "
                              "pass --teacher RUN")
        train_stun(request, opts)
        return [request.out]


def load_student(run: Path) -> STUNStudent:
    record = read_method_json(run, "stun")
    if not record.get("complete"):
        raise UalprError(f"{run}: STUN training has not finished; re-run it with --resume")
    # the architecture; the weights come from the student
    net = load_network(linked_run(run, record["teacher"]))
    normalized = bool(record.get("train", {}).get("normalized_head", False))
    return load_run_weights(run, STUNStudent(net, record["dim"], normalized), "student weights",
                            STUDENT_WEIGHTS)


def train_stun(request: TrainRequest, opts: STUNTrainOptions) -> None:
    """Distil the frozen teacher into a student with a variance head, through the one
    training loop (resumable per epoch)."""
    from ualpr.data.clouds import CloudDataset
    from ualpr.training import load_config
    from ualpr.training.augmentation import TrainAugmentation
    from ualpr.training.checkpoints import CONFIG_NAME
    from ualpr.training.distributed import init_distributed

    out = Path(request.out)
    refuse_to_overwrite(out, request.resume)
    out.mkdir(parents=True, exist_ok=True)
    teacher_run = Path(request.teacher).resolve()
    ctx = init_distributed(request.device or "auto")
    seed = request.seed or 0
    teacher = load_network(teacher_run).to(ctx.device).eval()
    augment = TrainAugmentation(load_config(teacher_run / CONFIG_NAME).augmentation, seed)
    if not opts.augment:
        augment.cfg = augment.cfg.model_copy(update={"enabled": False})
    for p in teacher.parameters():
        p.requires_grad_(False)
    training = find_training_set(request.data, teacher_run)
    dataset = CloudDataset(training, cache=True)
    torch.manual_seed(seed)
    dim = descriptor_dim(teacher, dataset[0][0][None].to(ctx.device))
    if opts.init == "scratch":
        from ualpr.models import build_model

        model = load_config(teacher_run / CONFIG_NAME).model
        net = build_model(model.name, **model.kwargs)  # fresh weights from the seed above
    else:
        net = copy.deepcopy(teacher)
    student = STUNStudent(net, dim, opts.normalized_head).to(ctx.device)
    for p in student.parameters():
        p.requires_grad_(True)
    objective = STUNObjective(teacher, TrainingClouds(dataset, opts.batch_size, seed, augment,
                                                      ctx), ctx)
    record = {"method": "stun", "teacher": str(teacher_run),
              "teacher_fingerprint": module_fingerprint(teacher), "dim": dim,
              "train": asdict(opts), "seed": seed}
    train_method_run(out, student, objective, Schedule(opts.epochs, opts.lr, opts.weight_decay),
                     record, seed=seed, resume=request.resume, progress=request.progress,
                     desc="stun epoch")

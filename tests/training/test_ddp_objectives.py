"""Every real objective through `fit` on two CPU processes (gloo) ends where one process ends.

Each objective (the triplet network, the packed ensemble's per-member triplets, PPE's MLS head,
STUN's student, the distilled heads, with and without a shared preparation) trains one epoch
of tiny networks on a tiny generated world, once under two processes and once in one. After it
both processes hold the same weights, and they are the one-process weights of the same global
batches. Batches of odd size are shared unequally (STUN, distilled, PPE), and the augmentation
of a share is drawn for its clouds' places in the whole batch.

The networks have no batch norm: each process normalises its share by the share's own
statistics, so a batch-norm network under DDP is not the one-process network of the global
batch (docs/training.md, "Several GPUs"); `ppe_batchnorm` (PPE's real head) checks only that
the processes agree.
"""

from __future__ import annotations

import copy
import os
import socket
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
import torch.nn.functional as F
from conftest import make_tiny_world
from safetensors.torch import load_file, save_file
from torch import nn

from ualpr.data.clouds import CloudDataset
from ualpr.data.sets import TrainingSet, load_training_set
from ualpr.methods.distilled import DistilledObjective, DistilledTrainOptions, MultiHeadNetwork
from ualpr.methods.ppe import PPEHead, PPEObjective
from ualpr.methods.runs import TrainingClouds
from ualpr.methods.stun import STUNObjective, STUNStudent
from ualpr.training.augmentation import TrainAugmentation
from ualpr.training.config import AugmentationConfig, parse_config
from ualpr.training.distributed import DistContext, init_distributed
from ualpr.training.loop import Objective, Schedule, fit
from ualpr.training.trainer import TripletObjective

WORLD = 2
DIM = 8
OBJECTIVES = ("triplet", "packed", "ppe", "stun", "distilled", "distilled_plain")
WITH_BATCH_NORM = ("ppe_batchnorm",)


class _PointNet(nn.Module):
    """Per-point MLP + max pool: clouds (B, N, 3) -> unit descriptors (B, DIM); no batch norm.

    Unit length because a distance loss on raw descriptors does not change when they all shift
    by one vector: the biases' gradients would be zero but for rounding, and Adam's first
    step turns rounding into steps of +-lr, different in one process and in two."""

    def __init__(self, seed: int) -> None:
        super().__init__()
        torch.manual_seed(seed)
        self.mlp = nn.Sequential(nn.Linear(3, 16), nn.ReLU(), nn.Linear(16, DIM))

    def forward(self, clouds: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.mlp(clouds).amax(dim=1), dim=-1)


class _PreparingNet(_PointNet):
    """A `_PointNet` that prepares its input once for several networks, as MinkLoc3D does
    (the distilled members and student then share one preparation)."""

    def prepare(self, clouds: torch.Tensor) -> torch.Tensor:
        return clouds - clouds.mean(dim=1, keepdim=True)

    def forward_prepared(self, x: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.mlp(x).amax(dim=1), dim=-1)

    def forward(self, clouds: torch.Tensor) -> torch.Tensor:
        return self.forward_prepared(self.prepare(clouds))


def _frozen(net: nn.Module) -> nn.Module:
    return net.eval().requires_grad_(False)


def _triplet(training: TrainingSet, ctx: DistContext, members: int) -> Objective:
    cfg = parse_config({"data": {"training_set": "tiny"}, "model": {"name": "tiny"},
                        "train": {"epochs": 1, "batch_size": 8, "lr": 1e-2},
                        "loss": {"members": members}})
    return TripletObjective(cfg, training, ctx)


def _clouds(training: TrainingSet, ctx: DistContext) -> TrainingClouds:
    """Batches of 7: an odd batch size, shared 4 + 3."""
    return TrainingClouds(CloudDataset(training, cache=True), 7, seed=0,
                          augment=TrainAugmentation(AugmentationConfig(), seed=0), ctx=ctx)


def _ppe(training: TrainingSet, ctx: DistContext, batch_norm: bool) -> tuple[nn.Module, Objective]:
    positives = [np.array([int(p) for p in training.tuples[i].positives if int(p) != i],
                          np.int64) for i in range(len(training))]
    descriptors = torch.randn(len(training), DIM, generator=torch.Generator().manual_seed(5))
    torch.manual_seed(6)
    head = PPEHead(DIM, 16)
    if not batch_norm:
        head.mlp[1] = nn.Identity()
    # batches of 5 pairs: shared 3 + 2, with positives across the two shares
    return head, PPEObjective(descriptors, positives, 5, seed=0, ctx=ctx)


def _build(name: str, data: Path, ctx: DistContext) -> tuple[nn.Module, Objective]:
    """The trained module and the objective of case `name`, the same in every process."""
    training = load_training_set(data / "training_queries_tiny.pickle")
    if name in ("triplet", "packed"):  # packed: two 4-d members side by side, a loss each
        return _PointNet(1), _triplet(training, ctx, members=2 if name == "packed" else 1)
    if name in ("ppe", "ppe_batchnorm"):
        return _ppe(training, ctx, batch_norm=name == "ppe_batchnorm")
    if name == "stun":
        teacher = _frozen(_PointNet(2))
        return STUNStudent(_PointNet(3), DIM), STUNObjective(teacher, _clouds(training, ctx), ctx)
    net = _PreparingNet if name == "distilled" else _PointNet
    members = [_frozen(net(seed)) for seed in (4, 5)]
    student = MultiHeadNetwork(copy.deepcopy(members[0]), DIM, heads=2, hidden=16)
    student.requires_grad_(True)
    opts = DistilledTrainOptions(heads=2, batch_size=7, lr=1e-2, backbone_lr=1e-3, hidden=16)
    return student, DistilledObjective(members, _clouds(training, ctx), opts, ctx)


def _train(name: str, data: Path, out: Path, ctx: DistContext) -> nn.Module:
    module, objective = _build(name, data, ctx)
    history = fit(module, objective, out, Schedule(1, 1e-2), seed=0, progress=False)
    assert history[0]["batches"] >= 2
    return module


def _worker(rank: int, port: int, data: str, out: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank),
                      WORLD_SIZE=str(WORLD), LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    ctx = init_distributed("cpu")
    try:
        for name in OBJECTIVES + WITH_BATCH_NORM:
            module = _train(name, Path(data), Path(out) / name / "ddp", ctx)
            save_file(module.state_dict(), str(Path(out) / name / f"rank{rank}.safetensors"))
    finally:
        dist.destroy_process_group()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Every case trained by two processes (one spawn for all), and by one."""
    root = tmp_path_factory.mktemp("ddp_objectives")
    data = make_tiny_world(root / "bench", length=60.0, points=64).root
    mp.spawn(_worker, args=(_free_port(), str(data), str(root)), nprocs=WORLD, join=True)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the workers: the same order of every sum
    try:
        for name in OBJECTIVES + WITH_BATCH_NORM:
            _train(name, data, root / name / "one", DistContext())
    finally:
        torch.set_num_threads(threads)
    return root


@pytest.mark.parametrize("name", OBJECTIVES)
def test_two_processes_train_every_objective_to_the_one_process_weights(runs: Path,
                                                                        name: str) -> None:
    rank0, rank1 = (load_file(runs / name / f"rank{r}.safetensors") for r in range(WORLD))
    saved = load_file(runs / name / "ddp" / "model.safetensors")
    one = load_file(runs / name / "one" / "model.safetensors")
    start = _build(name, runs / "bench", DistContext())[0].state_dict()
    assert rank0.keys() == rank1.keys() == saved.keys() == one.keys()
    for k in one:
        assert torch.equal(rank0[k], rank1[k]) and torch.equal(rank0[k], saved[k]), k
        torch.testing.assert_close(saved[k], one[k], rtol=0, atol=1e-6, msg=k)
    assert any(not torch.equal(one[k], start[k]) for k in one)  # it trained


@pytest.mark.parametrize("name", WITH_BATCH_NORM)
def test_batch_norm_networks_train_alike_on_every_process(runs: Path, name: str) -> None:
    """Gradients are averaged, so the weights agree; the running statistics are each
    process's own (the saved ones are process 0's)."""
    rank0, rank1 = (load_file(runs / name / f"rank{r}.safetensors") for r in range(WORLD))
    module = _build(name, runs / "bench", DistContext())[0]
    for k, _ in module.named_parameters():
        assert torch.equal(rank0[k], rank1[k]), k

"""DDP on two CPU processes (gloo): gathered-batch mining gives the single-process gradients."""

from __future__ import annotations

import os
import socket
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from torch import nn
from torch.nn.parallel import DistributedDataParallel

from ualpr.data.sets import load_training_set
from ualpr.training.distributed import DistContext, gather, gather_with_grad, init_distributed
from ualpr.training.loop import Objective, Schedule, fit, share
from ualpr.training.losses import BatchHardTripletLoss
from ualpr.training.mining import GeographicMasks
from ualpr.training.sampler import PairBatchSampler
from ualpr.training.trainer import compute_loss

WORLD = 2


class _TinyNet(nn.Module):
    """Per-point MLP + max pool; no batch norm, so per-process batch statistics cannot differ."""

    def __init__(self) -> None:
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(3, 16), nn.ReLU(), nn.Linear(16, 8))

    def forward(self, clouds: torch.Tensor) -> torch.Tensor:
        return self.mlp(clouds).amax(dim=1)


def _batch(pickle_path: Path) -> tuple[GeographicMasks, torch.Tensor, torch.Tensor]:
    ts = load_training_set(pickle_path)
    masks = GeographicMasks(ts)
    sampler = PairBatchSampler(masks, len(ts), batch_size=16, seed=0)
    sampler.set_epoch(1)
    labels = torch.tensor(sampler.global_batches()[0])
    clouds = torch.rand(len(labels), 64, 3, generator=torch.Generator().manual_seed(1)) * 2 - 1
    return masks, labels, clouds


def _worker(rank: int, port: int, pickle_path: str, out_dir: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank),
                      WORLD_SIZE=str(WORLD), LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    ctx = init_distributed("cpu")
    try:
        masks, labels, clouds = _batch(Path(pickle_path))
        share = len(labels) // WORLD
        part = slice(rank * share, (rank + 1) * share)
        torch.manual_seed(0)
        net = DistributedDataParallel(_TinyNet())
        loss, stats = compute_loss(net, clouds[part], labels[part], masks,
                                   BatchHardTripletLoss(margin=0.2), ctx)
        (loss * WORLD).backward()  # as `fit` does: DDP averages, each process owns its slice
        grads = {n: p.grad for n, p in net.module.named_parameters()}
        torch.save({"grads": grads, "stats": stats}, Path(out_dir) / f"rank{rank}.pt")
    finally:
        dist.destroy_process_group()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_process_gradients_match_one_process_on_the_whole_batch(tiny_world, tmp_path) -> None:
    pickle_path = tiny_world.root / "training_queries_tiny.pickle"
    mp.spawn(_worker, args=(_free_port(), str(pickle_path), str(tmp_path)), nprocs=WORLD,
             join=True)

    masks, labels, clouds = _batch(pickle_path)
    assert len(labels) % (2 * WORLD) == 0
    torch.manual_seed(0)
    model = _TinyNet()
    loss, stats = compute_loss(model, clouds, labels, masks, BatchHardTripletLoss(margin=0.2),
                               DistContext())
    loss.backward()
    assert stats["num_triplets"] > 0 and float(loss.detach()) > 0
    for rank in range(WORLD):
        got = torch.load(tmp_path / f"rank{rank}.pt", weights_only=True)
        assert got["stats"] == stats  # every process mined the same global batch
        for name, p in model.named_parameters():
            torch.testing.assert_close(got["grads"][name], p.grad, rtol=1e-5, atol=1e-7)


def _line() -> nn.Linear:
    torch.manual_seed(0)
    return nn.Linear(4, 1)


class _Regression(Objective):
    """A toy objective for the one training loop: least squares on fixed data, batches of 8
    shared out by `share`, the predictions gathered (what every objective does)."""

    def __init__(self, ctx: DistContext) -> None:
        super().__init__(ctx)
        g = torch.Generator().manual_seed(3)
        self.x = torch.randn(32, 4, generator=g)
        self.y = self.x @ torch.tensor([[1.0], [-2.0], [0.5], [3.0]])

    def batches(self, epoch: int) -> list[np.ndarray]:
        order = np.random.default_rng([0, epoch]).permutation(32)
        return [share(order[s:s + 8], self.ctx) for s in range(0, 32, 8)]

    def loss(self, module: nn.Module, batch: np.ndarray, epoch: int, step: int):
        idx = torch.from_numpy(batch)
        pred = gather_with_grad(module(self.x[idx]), self.ctx)
        loss = ((pred - gather(self.y[idx], self.ctx)) ** 2).mean()
        return loss, {"loss": float(loss.detach())}


def _fit_worker(rank: int, port: int, out_dir: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank),
                      WORLD_SIZE=str(WORLD), LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    ctx = init_distributed("cpu")
    try:
        fit(_line(), _Regression(ctx), Path(out_dir), Schedule(3, 0.05), seed=0, progress=False)
    finally:
        dist.destroy_process_group()


def test_the_loop_trains_a_toy_objective_under_ddp_as_in_one_process(tmp_path) -> None:
    """The loop wraps the trained module in DDP: two processes on halves of every batch end at
    the weights of one process on the whole batches (every real objective:
    test_ddp_objectives.py)."""
    from safetensors.torch import load_file

    mp.spawn(_fit_worker, args=(_free_port(), str(tmp_path / "ddp")), nprocs=WORLD, join=True)
    fit(_line(), _Regression(DistContext()), tmp_path / "one", Schedule(3, 0.05), seed=0,
        progress=False)
    ddp, one = load_file(tmp_path / "ddp" / "model.safetensors"), load_file(
        tmp_path / "one" / "model.safetensors")
    for k in one:
        torch.testing.assert_close(ddp[k], one[k], rtol=1e-5, atol=1e-6)
    assert not torch.equal(one["weight"], _line().weight)

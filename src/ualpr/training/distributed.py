"""Multi-process training with plain `torch.distributed`, launched by torchrun.

`init_distributed` reads RANK / WORLD_SIZE / LOCAL_RANK (torchrun sets them) and joins the group
with gloo on CPU or nccl on CUDA; without them it is a single process and nothing is initialised.
`gather_with_grad` concatenates every process's embeddings in rank order, keeping the autograd
graph of the local part, so batch-hard mining sees the whole global batch while each process
back-propagates only through its own samples.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

from ualpr.devices import resolve_device


@dataclass(frozen=True)
class DistContext:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed(device_choice: str) -> DistContext:
    """Join the process group torchrun describes, or return a single-process context.

    `device_choice` is any `ualpr.devices` spelling; `auto` and `cuda` take the process's
    LOCAL_RANK-th GPU."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", str(rank)))
    device = resolve_device(device_choice, local_rank)
    if world > 1 and not dist.is_initialized():
        backend = "nccl" if device.type == "cuda" else "gloo"
        if device.type == "cuda":
            torch.cuda.set_device(device)
        dist.init_process_group(backend=backend, rank=rank, world_size=world)
    return DistContext(rank, world, local_rank, device)


def gather_with_grad(x: torch.Tensor, ctx: DistContext) -> torch.Tensor:
    """All processes' `x` (equal shapes) in rank order; gradients flow into the local part only."""
    if not ctx.distributed:
        return x
    parts = [torch.empty_like(x) for _ in range(ctx.world_size)]
    dist.all_gather(parts, x.detach().contiguous())
    parts[ctx.rank] = x
    return torch.cat(parts)


def gather(x: torch.Tensor, ctx: DistContext) -> torch.Tensor:
    if not ctx.distributed:
        return x
    parts = [torch.empty_like(x) for _ in range(ctx.world_size)]
    dist.all_gather(parts, x.contiguous())
    return torch.cat(parts)

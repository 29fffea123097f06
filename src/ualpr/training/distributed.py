"""Multi-process training with plain `torch.distributed`, launched by torchrun.

`init_distributed` reads RANK / WORLD_SIZE / LOCAL_RANK (torchrun sets them) and joins the group
with gloo on CPU or nccl on CUDA; without them it is a single process and nothing is initialised.
`gather_with_grad` concatenates every process's outputs in rank order, keeping the autograd graph
of the local part, so an objective's loss (batch-hard mining, MLS over positive pairs, a mean)
is the whole global batch's while each process back-propagates only through its own samples.
A batch that does not divide by the world size is shared unequally; the gathers allow that.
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


def _all_gather(x: torch.Tensor, ctx: DistContext, dim: int) -> list[torch.Tensor]:
    """Every process's `x` in rank order; their sizes along `dim` may differ (an odd batch is
    shared unequally), collectives cannot: each part is padded to the longest and cut back."""
    size = torch.tensor([x.shape[dim]], device=x.device)
    sizes = [torch.empty_like(size) for _ in range(ctx.world_size)]
    dist.all_gather(sizes, size)
    counts = [int(n) for n in sizes]
    x = x.movedim(dim, 0)
    padded = x.new_zeros((max(counts), *x.shape[1:]))
    padded[:len(x)] = x
    parts = [torch.empty_like(padded) for _ in range(ctx.world_size)]
    dist.all_gather(parts, padded)
    return [p[:n].movedim(0, dim) for p, n in zip(parts, counts, strict=True)]


def gather_with_grad(x: torch.Tensor, ctx: DistContext, dim: int = 0) -> torch.Tensor:
    """All processes' `x` joined along `dim` in rank order; gradients flow into the local part
    only."""
    if not ctx.distributed:
        return x
    parts = _all_gather(x.detach(), ctx, dim)
    parts[ctx.rank] = x
    return torch.cat(parts, dim)


def gather(x: torch.Tensor, ctx: DistContext, dim: int = 0) -> torch.Tensor:
    """All processes' `x` joined along `dim` in rank order (no gradient)."""
    if not ctx.distributed:
        return x
    return torch.cat(_all_gather(x, ctx, dim), dim)

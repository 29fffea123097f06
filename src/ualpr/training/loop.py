"""One training loop for every objective: the base network's triplets, packed members, PPE's MLS
head, STUN's student and the distilled heads.

`fit(module, objective, ...)` trains `module`; an `Objective` owns what differs between runs:
the batches of an epoch and the loss of a batch, a `(loss, stats)` pair. `fit` owns what is the
same: a seed per epoch, the Adam optimiser and its step schedule, one progress bar and one line
per epoch, `metrics.csv`, a checkpoint after every epoch in the one format of
`ualpr.training.checkpoints` (safetensors weights + JSON state, optimiser included), resume
from the last complete epoch, the final `model.safetensors`, and DDP under torchrun.

The objective never holds the trained module: `fit` hands it to `loss` on every step, wrapped in
DistributedDataParallel under torchrun, so the network cannot be run around the wrapper (DDP
averages only the gradients of what went through its forward; anything else trains each
process apart, and only process 0's weights would be saved).

Epochs are numbered from 1. Resuming after epoch k replays epochs k+1.. exactly as an
uninterrupted run would: every epoch reseeds torch from (seed, epoch), and objectives derive
their own generators from (seed, epoch) too.
"""

from __future__ import annotations

import csv
import io
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from ualpr.errors import ConfigError, DataFormatError
from ualpr.fileio import write_text_atomic
from ualpr.training import checkpoints as ckpt
from ualpr.training.distributed import DistContext

EpochCallback = Callable[[int, dict[str, float]], None]


def epoch_seed(seed: int, epoch: int) -> int:
    """A torch seed for one epoch, independent of what happened in earlier epochs."""
    return int(np.random.SeedSequence([seed, epoch]).generate_state(1, np.uint64)[0] >> 1)


def share_slice(n: int, ctx: DistContext) -> slice:
    """Where this process's contiguous part of a global batch of `n` lies (`np.array_split`'s
    parts: the first `n % world_size` processes take one more)."""
    size, extra = divmod(n, ctx.world_size)
    start = ctx.rank * size + min(ctx.rank, extra)
    return slice(start, start + size + int(ctx.rank < extra))


def share(indices: np.ndarray, ctx: DistContext) -> np.ndarray:
    """This process's part of a global batch (all of it in a single process)."""
    if not ctx.distributed:
        return indices
    return indices[share_slice(len(indices), ctx)]


class Objective(ABC):
    """What one training run minimises, on the module `fit` trains and hands to `loss`.

    Under torchrun every process runs its share of each global batch through the module (one
    forward of it per step: all that trains must go through that forward) and gathers the
    outputs (`ualpr.training.distributed.gather_with_grad`), so the loss is the global batch's
    and agrees on every process. Subclasses define `batches` and `loss`, and may refine the
    rest; frozen networks (teachers) are theirs to hold, the trained module is not.
    """

    def __init__(self, ctx: DistContext = DistContext()) -> None:
        self.ctx = ctx

    @abstractmethod
    def batches(self, epoch: int) -> Iterable[Any]:
        """The batches of epoch `epoch`, in order, as this process iterates them (each global
        batch, or this process's share of it)."""

    @abstractmethod
    def loss(self, module: nn.Module, batch: Any, epoch: int,
             step: int) -> tuple[torch.Tensor, dict[str, float]]:
        """The loss of one global batch and statistics of it to average over the epoch, with
        this process's share run through `module` (the trained module, or its DDP wrapper)."""

    def param_groups(self, module: nn.Module, lr: float) -> list[dict[str, Any]]:
        """The optimiser's parameter groups of the trained module: every trainable parameter
        at `lr`."""
        return [{"params": [p for p in module.parameters() if p.requires_grad], "lr": lr}]

    def train_mode(self, module: nn.Module) -> None:
        """Put the trained module into training mode at the start of every epoch."""
        module.train()

    def epoch_info(self) -> dict[str, float]:
        """Extra columns of this epoch's metrics row, taken before `end_epoch`."""
        return {}

    def end_epoch(self, epoch: int, row: dict[str, float]) -> None:  # noqa: B027 - optional
        """What changes between epochs (the triplet sampler grows its batches)."""

    def state(self) -> dict[str, Any]:
        """JSON-able state a resume needs beyond the weights and the optimiser."""
        return {}

    def load_state(self, state: dict[str, Any], where: Path) -> None:  # noqa: B027 - optional
        """Restore `state()` from a checkpoint; a state that does not fit is a DataFormatError."""

    def postfix(self, stats: dict[str, float]) -> dict[str, str]:
        """What the progress bar shows after each step."""
        return {"loss": f"{stats['loss']:.4f}"}

    def summary(self, row: dict[str, float]) -> str:
        """The line printed after each epoch."""
        return f"loss {row['loss']:.4f}"


@dataclass(frozen=True)
class Schedule:
    """Adam with a step schedule: `epochs` epochs at `lr` (per the objective's parameter
    groups), `weight_decay`, and the learning rate times `gamma` at every epoch of
    `milestones`."""

    epochs: int
    lr: float
    weight_decay: float = 0.0
    milestones: tuple[int, ...] = ()
    gamma: float = 0.1


def _write_metrics(run_dir: Path, history: list[dict[str, float]]) -> None:
    buf = io.StringIO()
    columns = list(history[0]) if history else []
    writer = csv.DictWriter(buf, fieldnames=columns, extrasaction="ignore")
    writer.writeheader()
    for row in history:
        writer.writerow({k: (int(v) if k in ("epoch", "batch_size", "batches") else f"{v:.6g}")
                         for k, v in row.items() if k in columns})
    write_text_atomic(run_dir / "metrics.csv", buf.getvalue())


def _resume(run_dir: Path, device: torch.device, modules: dict[str, Any],
            objective: Objective) -> tuple[int, list[dict[str, float]]]:
    """The epoch to continue after and the history so far, everything restored in place."""
    done = ckpt.list_checkpoints(run_dir)
    if not done:
        if ckpt.legacy_checkpoints(run_dir):
            raise ConfigError(f"--resume: {run_dir} holds checkpoints of an earlier ualpr "
                              "(epoch_NNN.pt), which cannot be resumed; start the run afresh "
                              "in another folder")
        return 0, []
    epoch, stem = done[-1]
    where = stem.with_suffix(".json")
    state = ckpt.load_state(stem, device, keys=("epoch", "history", *modules, "objective"))
    for name, target in modules.items():
        if target is not None:
            ckpt.apply_state(target, state[name], where, f"the {name}'s state")
    objective.load_state(state["objective"], where)
    history = state["history"]
    if not (isinstance(history, list) and all(isinstance(r, dict) for r in history)):
        raise DataFormatError(f"{where}: 'history' is not a list of epoch records")
    return epoch, list(history)


def fit(
    module: nn.Module, objective: Objective, run_dir: str | Path, schedule: Schedule, *,
    seed: int, resume: bool = False, progress: bool = True, desc: str = "epoch",
    keep_checkpoints: int | None = None, on_epoch_end: EpochCallback | None = None,
    writer: Any = None,
) -> list[dict[str, float]]:
    """Train `module` on `objective` for `schedule`; returns the per-epoch metrics. Writes
    `run_dir/checkpoints/`, `metrics.csv` and `model.safetensors` (the main process does).

    Under torchrun the module is wrapped in DDP, which averages the processes' gradients; each
    process back-propagates the global batch's loss through its own share only, so the loss is
    multiplied by the world size to make the average the global batch's gradient.

    `on_epoch_end(epoch, row)` runs after each epoch's checkpoint is written (an exception there
    stops training like a kill would); `writer` is an optional scalar logger with
    `add_scalar(tag, value, step)` (TensorBoard's).
    """
    from torch.nn.parallel import DistributedDataParallel

    run_dir = Path(run_dir)
    ctx = objective.ctx
    optimizer = torch.optim.Adam(objective.param_groups(module, schedule.lr), lr=schedule.lr,
                                 weight_decay=schedule.weight_decay)
    scheduler = (torch.optim.lr_scheduler.MultiStepLR(optimizer, list(schedule.milestones),
                                                      schedule.gamma)
                 if schedule.milestones else None)
    modules = {"model": module, "optimizer": optimizer, "scheduler": scheduler}
    start, history = _resume(run_dir, ctx.device, modules, objective) if resume else (0, [])
    step_module = module
    if ctx.distributed:
        local = [ctx.device.index] if ctx.device.type == "cuda" else None
        step_module = DistributedDataParallel(module, device_ids=local)
    for epoch in range(start + 1, schedule.epochs + 1):
        torch.manual_seed(epoch_seed(seed, epoch))
        objective.train_mode(module)
        sums: dict[str, float] = {}
        batches = 0
        t0 = time.perf_counter()
        bar = tqdm(objective.batches(epoch), desc=f"{desc} {epoch}/{schedule.epochs}",
                   leave=False, disable=not (progress and ctx.is_main), dynamic_ncols=True)
        for step, batch in enumerate(bar):
            loss, stats = objective.loss(step_module, batch, epoch, step)
            optimizer.zero_grad(set_to_none=True)
            (loss * ctx.world_size).backward()
            optimizer.step()
            batches += 1
            for k, v in stats.items():
                sums[k] = sums.get(k, 0.0) + v
            bar.set_postfix(objective.postfix(stats))
        bar.close()
        row = {"epoch": epoch, **objective.epoch_info(),
               "lr": optimizer.param_groups[0]["lr"], "batches": batches,
               **{k: v / max(batches, 1) for k, v in sums.items()},
               "seconds": time.perf_counter() - t0}
        if scheduler is not None:
            scheduler.step()
        objective.end_epoch(epoch, row)
        history.append(row)
        if ctx.is_main:
            ckpt.save_state(ckpt.checkpoint_path(run_dir, epoch), {
                "epoch": epoch, "model": module.state_dict(),
                "optimizer": optimizer.state_dict(),
                "scheduler": None if scheduler is None else scheduler.state_dict(),
                "objective": objective.state(), "history": history,
            })
            ckpt.prune_checkpoints(run_dir, keep_checkpoints)
            _write_metrics(run_dir, history)
            if writer is not None:
                for k, v in row.items():
                    if k != "epoch":
                        writer.add_scalar(f"train/{k}", v, epoch)
            if progress:
                tqdm.write(f"{desc} {epoch}/{schedule.epochs}: {objective.summary(row)} "
                           f"({row['seconds']:.1f} s)")
        if on_epoch_end is not None:
            on_epoch_end(epoch, row)
    if ctx.is_main:
        ckpt.save_weights(run_dir / ckpt.MODEL_NAME, module)
    if ctx.distributed:
        torch.distributed.barrier()
    return history

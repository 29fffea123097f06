"""The base network's training: geographic batch-hard triplets on pairs of positives.

`train(cfg, data_dir, run_dir)` trains one network with `TripletObjective` through the one
training loop (`ualpr.training.loop.fit`) and leaves in `run_dir`: `config.yaml` (the resolved
config), `checkpoints/epoch_NNN.{safetensors,json}` (one per epoch, the last few kept),
`metrics.csv` (one row per epoch), `environment.json` and `model.safetensors` (final weights).
It is deterministic on CPU for a given seed (and thread count; `ualpr.reproducibility` removes
two hazards of MKL first): the model is initialised after `torch.manual_seed(seed)`, and the
loop reseeds torch and the sampler's and augmentation's generators from (seed, epoch).

Launched by torchrun, each process trains on a slice of every global batch; embeddings are
gathered for mining, so every process computes the global batch's loss (the loop scales it by
the world size, because DDP averages gradients while each process back-propagates only through
its own slice).
"""

from __future__ import annotations

import importlib.util
import json
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.utils.data import DataLoader

from ualpr.data.clouds import CloudDataset, collate_clouds
from ualpr.data.recipe import recipe_of_training_data
from ualpr.data.sets import TrainingSet, load_training_set
from ualpr.errors import ConfigError, DataFormatError
from ualpr.fileio import remove_stale_temps, write_text_atomic
from ualpr.models import build_model
from ualpr.reproducibility import prepare_cpu_math
from ualpr.training import checkpoints as ckpt
from ualpr.training.augmentation import TrainAugmentation
from ualpr.training.config import TrainConfig, load_config
from ualpr.training.distributed import DistContext, gather, gather_with_grad, init_distributed
from ualpr.training.loop import EpochCallback, Objective, Schedule, fit
from ualpr.training.losses import build_loss
from ualpr.training.mining import GeographicMasks
from ualpr.training.sampler import PairBatchSampler


def training_pickle_path(cfg: TrainConfig, data_dir: Path) -> Path:
    ts = cfg.data.training_set
    path = data_dir / ts if ts.endswith(".pickle") else data_dir / f"training_queries_{ts}.pickle"
    if not path.is_file():
        known = sorted(p.name for p in data_dir.glob("training_queries_*.pickle"))
        raise ConfigError(f"data.training_set {ts!r}: {path} not found"
                          + (f" (found: {', '.join(known)})" if known else ""))
    return path


def open_training_set(cfg: TrainConfig, data_dir: str | Path) -> TrainingSet:
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise ConfigError(f"--data {data_dir}: not a folder")
    root = data_dir / cfg.data.root if cfg.data.root else None
    return load_training_set(training_pickle_path(cfg, data_dir), root=root)


def compute_loss(
    model: nn.Module,
    clouds: torch.Tensor,
    labels: torch.Tensor,
    masks: GeographicMasks,
    loss_fn: nn.Module,
    ctx: DistContext,
    members: int = 1,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Loss on the global batch from this process's slice (the whole batch in one process).

    The loss and the stats describe the global batch and agree on every process (its gradient
    flows through this process's slice only; `fit` scales it for DDP's averaging).
    `members` > 1: the descriptor holds that many members side by side (a packed ensemble),
    each learning from its own loss, as separately trained members would (one loss on the
    joined descriptor would train one network, not an ensemble).
    """
    embeddings = gather_with_grad(model(clouds), ctx)
    all_labels = gather(labels.to(ctx.device), ctx)
    pos, neg = masks(all_labels)
    if members == 1:
        return loss_fn(embeddings, pos, neg)
    parts = [loss_fn(e, pos, neg) for e in embeddings.chunk(members, dim=1)]
    loss = torch.stack([p[0] for p in parts]).mean()
    stats = {k: sum(p[1][k] for p in parts) / members for k in parts[0][1]}
    return loss, stats


class TripletObjective(Objective):
    """Batch-hard triplets over batches of positive pairs, with the config's augmentation; the
    batch grows when too few triplets still violate the margin."""

    def __init__(self, cfg: TrainConfig, training_set: TrainingSet, ctx: DistContext) -> None:
        super().__init__(ctx)
        self.cfg = cfg
        self.masks = GeographicMasks(training_set)
        self.sampler = PairBatchSampler(
            self.masks, len(training_set), cfg.train.batch_size, cfg.train.batch_size_limit,
            cfg.train.batch_expansion_rate, seed=cfg.seed, rank=ctx.rank,
            world_size=ctx.world_size,
        )
        self.loss_fn = build_loss(cfg.loss.name, cfg.loss.margin, cfg.loss.swap)
        self.augment = TrainAugmentation(cfg.augmentation, cfg.seed)
        self.loader = DataLoader(CloudDataset(training_set, cache=cfg.data.cache),
                                 batch_sampler=self.sampler, collate_fn=collate_clouds,
                                 num_workers=cfg.data.num_workers,
                                 pin_memory=ctx.device.type == "cuda")

    def batches(self, epoch: int) -> Iterable[tuple[torch.Tensor, torch.Tensor]]:
        self.sampler.set_epoch(epoch)
        return self.loader

    def loss(self, module: nn.Module, batch: tuple[torch.Tensor, torch.Tensor], epoch: int,
             step: int) -> tuple[torch.Tensor, dict[str, float]]:
        clouds, labels = batch
        clouds = self.augment(clouds, epoch, step, offset=self.ctx.rank * len(clouds))
        clouds = clouds.to(self.ctx.device, non_blocking=True)
        return compute_loss(module, clouds, labels, self.masks, self.loss_fn, self.ctx,
                            self.cfg.loss.members)

    def epoch_info(self) -> dict[str, float]:
        return {"batch_size": self.sampler.batch_size}

    def end_epoch(self, epoch: int, row: dict[str, float]) -> None:
        if row.get("non_zero_rate", 0.0) < self.cfg.train.batch_expansion_threshold:
            self.sampler.expand_batch()

    def state(self) -> dict[str, Any]:
        return {"sampler": self.sampler.state_dict()}

    def load_state(self, state: dict[str, Any], where: Path) -> None:
        ckpt.apply_state(self.sampler, state.get("sampler"), where, "the sampler's state")

    def postfix(self, stats: dict[str, float]) -> dict[str, str]:
        return {"loss": f"{stats['loss']:.3f}", "nz": f"{stats['non_zero_rate']:.2f}",
                "pos": f"{stats['mean_pos_dist']:.2f}", "neg": f"{stats['mean_neg_dist']:.2f}",
                "bs": str(self.sampler.batch_size)}

    def summary(self, row: dict[str, float]) -> str:
        return (f"loss {row['loss']:.4f} non-zero {row['non_zero_rate']:.2f} pos "
                f"{row['mean_pos_dist']:.3f} neg {row['mean_neg_dist']:.3f} batch "
                f"{int(row['batch_size'])}")


def _tensorboard(run_dir: Path, enabled: bool) -> Any:
    """A TensorBoard writer when asked for; asked for without TensorBoard installed is an error,
    not a log that silently never appears."""
    if not enabled:
        return None
    if importlib.util.find_spec("tensorboard") is None:
        raise ConfigError(f"{run_dir}: the training config asks for `tensorboard: true`, but "
                          "TensorBoard is not installed (pip install tensorboard), or set "
                          "`tensorboard: false`")
    from torch.utils.tensorboard import SummaryWriter

    return SummaryWriter(str(run_dir / "tensorboard"))


def _record_environment(run_dir: Path, start_epoch: int, world_size: int) -> None:
    """Append what this (re)start ran on to `environment.json`: versions, machine and thread
    count. Float results differ between thread counts (the order of parallel sums), so a run
    that will not reproduce bit for bit can be told apart from a bug."""
    from ualpr.provenance import environment_info

    path = run_dir / "environment.json"
    sessions = json.loads(path.read_text()) if path.is_file() else []
    sessions.append({"start_epoch": start_epoch, "world_size": world_size, **environment_info()})
    write_text_atomic(path, json.dumps(sessions, indent=2) + "\n")


def _prepare_run_dir(cfg: TrainConfig, run_dir: Path, resume: bool) -> bool:
    """Write or check `config.yaml`; whether there is a run to resume."""
    config_path = run_dir / ckpt.CONFIG_NAME
    remove_stale_temps(run_dir)  # what a killed run was writing when it died
    started = (bool(ckpt.list_checkpoints(run_dir)) or bool(ckpt.legacy_checkpoints(run_dir))
               or (run_dir / ckpt.MODEL_NAME).exists()
               or (run_dir / ckpt.LEGACY_MODEL_NAME).exists())
    if resume and not config_path.is_file() and not started:
        resume = False  # killed before its config was written: nothing to resume, start afresh
    if not resume:
        if started:
            raise ConfigError(f"--out {run_dir}: already holds a training run; pass --resume "
                              "to continue it or choose another folder")
        run_dir.mkdir(parents=True, exist_ok=True)
        write_text_atomic(config_path, cfg.to_yaml())
        return False
    if not config_path.is_file():
        raise ConfigError(f"--resume: {run_dir} holds no {ckpt.CONFIG_NAME}; nothing to resume")
    saved = load_config(config_path)
    if saved != cfg:
        old, new = saved.model_dump(mode="json"), cfg.model_dump(mode="json")
        diff = sorted(k for k in new if old.get(k) != new.get(k))
        raise ConfigError(f"--resume: the config differs from {config_path} in {', '.join(diff)}; "
                          "resume with the run's own config")
    return True


def check_positive_pairs(training_set: TrainingSet) -> None:
    """Training learns from pairs of positives (geographic neighbours); refuse, before any
    work, a set with fewer than two anchors that have one (it would train zero batches and write
    an untrained model as if it were trained)."""
    anchors = sum(1 for i, t in training_set.tuples.items()
                  if any(int(p) != i for p in t.positives))
    if anchors < 2:
        raise DataFormatError(
            f"{training_set.name}: {anchors} of {len(training_set)} training tuples have a "
            "positive (another submap close enough); training needs pairs of positives, so "
            "there is nothing to train on (are the submaps of one area, in one frame?)")


def train(
    cfg: TrainConfig,
    data_dir: str | Path,
    run_dir: str | Path,
    *,
    resume: bool = False,
    progress: bool = True,
    on_epoch_end: EpochCallback | None = None,
    model_factory: Callable[[], nn.Module] | None = None,
    label: str = "",
) -> Path:
    """Train per `cfg` on the benchmark folder `data_dir`; returns the path of the final
    weights (`model.safetensors`).

    `on_epoch_end(epoch, stats)` runs after each epoch's checkpoint is written (an exception
    there stops training like a kill would). `model_factory` replaces `build_model` (tests).
    `label` names the run in the progress bar (which ensemble member, which fold).
    """
    run_dir = Path(run_dir)
    prepare_cpu_math()
    ctx = init_distributed(cfg.device)
    training_set = open_training_set(cfg, data_dir)
    if len(training_set) < 4:
        raise DataFormatError(f"{training_set.name}: only {len(training_set)} training tuples")
    check_positive_pairs(training_set)
    resuming = _prepare_run_dir(cfg, run_dir, resume) if ctx.is_main else resume
    if ctx.is_main:
        done = ckpt.list_checkpoints(run_dir) if resuming else []
        _record_environment(run_dir, done[-1][0] if done else 0, ctx.world_size)
        # how the training submaps were made travels with the weights (ualpr.localize)
        recipe_of_training_data(training_pickle_path(cfg, Path(data_dir))).write(run_dir)
    if ctx.distributed:
        holder = [resuming]
        torch.distributed.broadcast_object_list(holder, src=0)
        resuming = bool(holder[0])

    torch.manual_seed(cfg.seed)
    model = model_factory() if model_factory is not None else build_model(cfg.model.name,
                                                                          **cfg.model.kwargs)
    model = model.to(ctx.device)
    objective = TripletObjective(cfg, training_set, ctx)
    schedule = Schedule(cfg.train.epochs, cfg.train.lr, cfg.train.weight_decay,
                        tuple(cfg.train.milestones), cfg.train.gamma)
    writer = _tensorboard(run_dir, cfg.tensorboard) if ctx.is_main else None
    try:
        fit(model, objective, run_dir, schedule, seed=cfg.seed, resume=resuming,
            progress=progress, keep_checkpoints=cfg.keep_checkpoints, on_epoch_end=on_epoch_end,
            writer=writer, desc=f"{label} epoch" if label else "epoch")
    finally:
        if writer is not None:
            writer.close()
    return run_dir / ckpt.MODEL_NAME


def train_from_files(
    config_path: str | Path, data_dir: str | Path, run_dir: str | Path, *,
    seed: int | None = None, device: str | None = None, resume: bool = False,
    progress: bool = True,
) -> Path:
    """`ualpr train`: load the config, apply the CLI overrides, train."""
    cfg = load_config(config_path)
    updates: dict[str, Any] = {}
    if seed is not None:
        updates["seed"] = seed
    if device is not None:
        updates["device"] = device
    if updates:
        cfg = cfg.model_copy(update=updates)
    return train(cfg, data_dir, run_dir, resume=resume, progress=progress)

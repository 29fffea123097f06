"""The training loop: geographic batch-hard triplets, augmentation, checkpoints, resume, DDP.

`train(cfg, data_dir, run_dir)` trains one network and leaves in `run_dir`: `config.yaml` (the
resolved config), `checkpoints/epoch_NNN.pt` (one per epoch, the last few kept), `metrics.csv`
(one row per epoch) and `model.pt` (final weights). It is deterministic on CPU for a given seed
(and thread count; `ualpr.reproducibility` removes two hazards of MKL first):
the model is initialised after `torch.manual_seed(seed)`, and each epoch reseeds torch and derives
the sampler's and the augmentation's Generators from (seed, epoch), so resuming from epoch k's
checkpoint replays epochs k+1.. exactly as an uninterrupted run would.

Launched by torchrun, each process trains on a slice of every global batch; embeddings are
gathered for mining and the loss is scaled by the world size, because DDP averages gradients
while each process back-propagates only through its own slice.
"""

from __future__ import annotations

import csv
import importlib.util
import io
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader
from tqdm import tqdm

from ualpr.data.clouds import CloudDataset, collate_clouds
from ualpr.data.sets import TrainingSet, load_training_set
from ualpr.errors import ConfigError, DataFormatError
from ualpr.fileio import remove_stale_temps, write_bytes_atomic, write_text_atomic
from ualpr.models import build_model
from ualpr.reproducibility import prepare_cpu_math
from ualpr.training import checkpoints as ckpt
from ualpr.training.augmentation import TrainAugmentation
from ualpr.training.config import TrainConfig, load_config
from ualpr.training.distributed import DistContext, gather, gather_with_grad, init_distributed
from ualpr.training.losses import MaskedLoss, build_loss
from ualpr.training.mining import GeographicMasks
from ualpr.training.sampler import PairBatchSampler

METRIC_COLUMNS = (
    "epoch", "batch_size", "lr", "batches", "loss", "non_zero_rate", "num_triplets",
    "mean_pos_dist", "mean_neg_dist", "embedding_norm", "seconds",
)

EpochCallback = Callable[[int, dict[str, float]], None]


def epoch_seed(seed: int, epoch: int) -> int:
    """A torch seed for one epoch, independent of what happened in earlier epochs."""
    return int(np.random.SeedSequence([seed, epoch]).generate_state(1, np.uint64)[0] >> 1)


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
    loss_fn: MaskedLoss,
    ctx: DistContext,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Loss on the global batch from this process's slice (the whole batch in one process).

    The returned loss is scaled so that DDP's gradient averaging yields the gradient of the
    global-batch loss; the stats describe the global batch and agree on every process.
    """
    embeddings = gather_with_grad(model(clouds), ctx)
    all_labels = gather(labels.to(ctx.device), ctx)
    pos, neg = masks(all_labels)
    groups = getattr(getattr(model, "module", model), "descriptor_groups", 1)
    if groups == 1:
        loss, stats = loss_fn(embeddings, pos, neg)
        return loss * ctx.world_size, stats
    # A packed ensemble: each member learns from its own loss, as separately trained members
    # would (one loss on the joined descriptor would train one network, not an ensemble).
    parts = [loss_fn(e, pos, neg) for e in embeddings.chunk(groups, dim=1)]
    loss = torch.stack([p[0] for p in parts]).mean()
    stats = {k: sum(p[1][k] for p in parts) / groups for k in parts[0][1]}
    return loss * ctx.world_size, stats


@dataclass
class _EpochStats:
    sums: dict[str, float] = field(default_factory=dict)
    batches: int = 0

    def add(self, stats: dict[str, float]) -> None:
        self.batches += 1
        for k, v in stats.items():
            self.sums[k] = self.sums.get(k, 0.0) + v

    def mean(self, key: str) -> float:
        return self.sums.get(key, 0.0) / max(self.batches, 1)


def _write_metrics(run_dir: Path, history: list[dict[str, float]]) -> None:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=METRIC_COLUMNS, extrasaction="ignore")
    writer.writeheader()
    for row in history:
        writer.writerow({k: (int(v) if k in ("epoch", "batch_size", "batches") else f"{v:.6g}")
                         for k, v in row.items() if k in METRIC_COLUMNS})
    write_text_atomic(run_dir / "metrics.csv", buf.getvalue())


def _tensorboard(run_dir: Path, enabled: bool) -> Any:
    if not enabled or importlib.util.find_spec("tensorboard") is None:
        return None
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


def _prepare_run_dir(cfg: TrainConfig, run_dir: Path, resume: bool) -> int:
    """Write or check `config.yaml`; the epoch to resume after (0 for a fresh run)."""
    config_path = run_dir / ckpt.CONFIG_NAME
    remove_stale_temps(run_dir)  # what a killed run was writing when it died
    done = ckpt.list_checkpoints(run_dir)
    if resume and not config_path.is_file() and not done \
            and not (run_dir / ckpt.MODEL_NAME).exists():
        resume = False  # killed before its config was written: nothing to resume, start afresh
    if not resume:
        if done or (run_dir / ckpt.MODEL_NAME).exists():
            raise ConfigError(f"--out {run_dir}: already holds a training run; pass --resume "
                              "to continue it or choose another folder")
        run_dir.mkdir(parents=True, exist_ok=True)
        write_text_atomic(config_path, cfg.to_yaml())
        return 0
    if not config_path.is_file():
        raise ConfigError(f"--resume: {run_dir} holds no {ckpt.CONFIG_NAME}; nothing to resume")
    saved = load_config(config_path)
    if saved != cfg:
        old, new = saved.model_dump(mode="json"), cfg.model_dump(mode="json")
        diff = sorted(k for k in new if old.get(k) != new.get(k))
        raise ConfigError(f"--resume: the config differs from {config_path} in {', '.join(diff)}; "
                          "resume with the run's own config")
    return done[-1][0] if done else 0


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
) -> Path:
    """Train per `cfg` on the benchmark folder `data_dir`; returns the path of `model.pt`.

    `on_epoch_end(epoch, stats)` runs after each epoch's checkpoint is written (an exception
    there stops training like a kill would). `model_factory` replaces `build_model` (tests).
    """
    run_dir = Path(run_dir)
    prepare_cpu_math()
    ctx = init_distributed(cfg.device)
    training_set = open_training_set(cfg, data_dir)
    if len(training_set) < 4:
        raise DataFormatError(f"{training_set.name}: only {len(training_set)} training tuples")
    check_positive_pairs(training_set)
    start_epoch = _prepare_run_dir(cfg, run_dir, resume) if ctx.is_main else 0
    if ctx.is_main:
        _record_environment(run_dir, start_epoch, ctx.world_size)
    if ctx.distributed:
        holder = [start_epoch]
        torch.distributed.broadcast_object_list(holder, src=0)
        start_epoch = int(holder[0])

    torch.manual_seed(cfg.seed)
    if model_factory is not None:
        model = model_factory()
    else:
        model = build_model(cfg.model.name, **cfg.model.kwargs)
    model = model.to(ctx.device)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.train.lr,
                                 weight_decay=cfg.train.weight_decay)
    scheduler = torch.optim.lr_scheduler.MultiStepLR(optimizer, cfg.train.milestones,
                                                     cfg.train.gamma)
    masks = GeographicMasks(training_set)
    sampler = PairBatchSampler(
        masks, len(training_set), cfg.train.batch_size, cfg.train.batch_size_limit,
        cfg.train.batch_expansion_rate, seed=cfg.seed, rank=ctx.rank, world_size=ctx.world_size,
    )
    history: list[dict[str, float]] = []
    if start_epoch:
        path = ckpt.checkpoint_path(run_dir, start_epoch)
        state = ckpt.load_checkpoint(path, ctx.device, keys=(
            "model", "optimizer", "scheduler", "sampler", "history"))
        ckpt.apply_state(model, state["model"], path, "the model's weights")
        ckpt.apply_state(optimizer, state["optimizer"], path, "the optimiser's state")
        ckpt.apply_state(scheduler, state["scheduler"], path, "the scheduler's state")
        ckpt.apply_state(sampler, state["sampler"], path, "the sampler's state")
        if not (isinstance(state["history"], list)
                and all(isinstance(r, dict) for r in state["history"])):
            raise DataFormatError(f"{path}: 'history' is not a list of epoch records")
        history = list(state["history"])
    net: nn.Module = model
    if ctx.distributed:
        net = DistributedDataParallel(
            model, device_ids=[ctx.device.index] if ctx.device.type == "cuda" else None
        )
    loss_fn = build_loss(cfg.loss.name, cfg.loss.margin, cfg.loss.swap)
    augment = TrainAugmentation(cfg.augmentation, cfg.seed)
    dataset = CloudDataset(training_set, cache=cfg.data.cache)
    loader = DataLoader(dataset, batch_sampler=sampler, collate_fn=collate_clouds,
                        num_workers=cfg.data.num_workers,
                        pin_memory=ctx.device.type == "cuda")
    writer = _tensorboard(run_dir, cfg.tensorboard) if ctx.is_main else None

    for epoch in range(start_epoch + 1, cfg.train.epochs + 1):
        torch.manual_seed(epoch_seed(cfg.seed, epoch))
        sampler.set_epoch(epoch)
        net.train()
        epoch_stats = _EpochStats()
        t0 = time.perf_counter()
        bar = tqdm(loader, desc=f"epoch {epoch}/{cfg.train.epochs}", leave=False,
                   disable=not (progress and ctx.is_main), dynamic_ncols=True)
        for step, (clouds, labels) in enumerate(bar):
            clouds = augment(clouds, epoch, step, offset=ctx.rank * len(clouds))
            clouds = clouds.to(ctx.device, non_blocking=True)
            loss, stats = compute_loss(net, clouds, labels, masks, loss_fn, ctx)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            epoch_stats.add(stats)
            bar.set_postfix(loss=f"{stats['loss']:.3f}", nz=f"{stats['non_zero_rate']:.2f}",
                            pos=f"{stats['mean_pos_dist']:.2f}",
                            neg=f"{stats['mean_neg_dist']:.2f}", bs=sampler.batch_size)
        bar.close()
        row = {
            "epoch": epoch, "batch_size": sampler.batch_size,
            "lr": optimizer.param_groups[0]["lr"], "batches": epoch_stats.batches,
            **{k: epoch_stats.mean(k) for k in (
                "loss", "non_zero_rate", "num_triplets", "mean_pos_dist", "mean_neg_dist",
                "embedding_norm")},
            "seconds": time.perf_counter() - t0,
        }
        scheduler.step()
        if row["non_zero_rate"] < cfg.train.batch_expansion_threshold:
            sampler.expand_batch()
        history.append(row)
        if ctx.is_main:
            ckpt.save_checkpoint(ckpt.checkpoint_path(run_dir, epoch), {
                "epoch": epoch, "model": model.state_dict(),
                "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
                "sampler": sampler.state_dict(), "history": history,
            })
            ckpt.prune_checkpoints(run_dir, cfg.keep_checkpoints)
            _write_metrics(run_dir, history)
            if writer is not None:
                for k, v in row.items():
                    if k != "epoch":
                        writer.add_scalar(f"train/{k}", v, epoch)
            if progress:
                tqdm.write(f"epoch {epoch}: loss {row['loss']:.4f} non-zero "
                           f"{row['non_zero_rate']:.2f} pos {row['mean_pos_dist']:.3f} neg "
                           f"{row['mean_neg_dist']:.3f} batch {row['batch_size']} "
                           f"({row['seconds']:.1f} s)")
        if on_epoch_end is not None:
            on_epoch_end(epoch, row)

    if writer is not None:
        writer.close()
    final = run_dir / ckpt.MODEL_NAME
    if ctx.is_main:
        buf = io.BytesIO()
        torch.save(model.state_dict(), buf)
        write_bytes_atomic(final, buf.getvalue())
    if ctx.distributed:
        torch.distributed.barrier()
    return final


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

"""Checkpoints that are safe to open: tensors and plain data only, loaded with weights_only=True.

`RUN_DIR/checkpoints/epoch_NNN.pt` holds everything a resume needs (model, optimizer, scheduler,
sampler batch size, metric history); it is written atomically, so a run killed mid-save leaves
the previous checkpoint intact. `RUN_DIR/model.pt` holds the final weights alone and
`RUN_DIR/config.yaml` the resolved config; `load_trained_model` needs nothing else.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import torch
from torch import nn

from ualpr.errors import ConfigError, DataFormatError
from ualpr.fileio import atomic_path
from ualpr.models import build_model
from ualpr.training.config import TrainConfig, load_config

CHECKPOINT_DIR = "checkpoints"
CONFIG_NAME = "config.yaml"
MODEL_NAME = "model.pt"
FORMAT_VERSION = 1
_EPOCH_RE = re.compile(r"epoch_(\d{3,})\.pt$")


def checkpoint_path(run_dir: str | Path, epoch: int) -> Path:
    return Path(run_dir) / CHECKPOINT_DIR / f"epoch_{epoch:03d}.pt"


def list_checkpoints(run_dir: str | Path) -> list[tuple[int, Path]]:
    """(epoch, path) of every complete checkpoint, oldest first."""
    folder = Path(run_dir) / CHECKPOINT_DIR
    if not folder.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in folder.iterdir() if (m := _EPOCH_RE.match(p.name))]
    return sorted(found)


def save_checkpoint(path: str | Path, state: dict[str, Any]) -> None:
    with atomic_path(path) as tmp:
        torch.save({"format": FORMAT_VERSION, **state}, tmp)


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Open a checkpoint without unpickling arbitrary objects."""
    path = Path(path)
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except FileNotFoundError:
        raise DataFormatError(f"{path}: checkpoint not found") from None
    except Exception as exc:  # torch raises UnpicklingError, RuntimeError, ... for bad files
        raise DataFormatError(f"{path}: not a loadable weights-only checkpoint: {exc}") from None
    if not isinstance(state, dict):
        raise DataFormatError(f"{path}: expected a dict of tensors, found {type(state).__name__}")
    return state


def prune_checkpoints(run_dir: str | Path, keep: int | None) -> None:
    if keep is None:
        return
    for _, path in list_checkpoints(run_dir)[:-keep]:
        path.unlink(missing_ok=True)


def load_trained_model(
    run_dir: str | Path, device: str | torch.device = "cpu", checkpoint: str | Path | None = None,
) -> nn.Module:
    """The trained network of a run, in eval mode: built from `config.yaml`, weights from
    `model.pt` (or from `checkpoint`, an epoch checkpoint or weights file, if given)."""
    run_dir = Path(run_dir)
    config_path = run_dir / CONFIG_NAME
    if not config_path.is_file():
        raise ConfigError(f"{run_dir}: not a training run (no {CONFIG_NAME})")
    cfg: TrainConfig = load_config(config_path)
    model = build_model(cfg.model.name, **cfg.model.kwargs)
    weights = Path(checkpoint) if checkpoint is not None else run_dir / MODEL_NAME
    if checkpoint is None and not weights.is_file():
        done = list_checkpoints(run_dir)
        if not done:
            raise DataFormatError(f"{run_dir}: no {MODEL_NAME} and no epoch checkpoints")
        weights = done[-1][1]
    state = load_checkpoint(weights, map_location=device)
    state = state.get("model", state)
    try:
        model.load_state_dict(state)
    except RuntimeError as exc:
        raise DataFormatError(f"{weights}: weights do not fit {cfg.model.name!r}: "
                              f"{str(exc).splitlines()[0]}") from None
    return model.to(device).eval()

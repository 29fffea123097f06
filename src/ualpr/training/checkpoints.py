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
from ualpr.fileio import atomic_path, regular_file_size
from ualpr.models import build_model
from ualpr.training.config import TrainConfig, load_config

CHECKPOINT_DIR = "checkpoints"
CONFIG_NAME = "config.yaml"
MODEL_NAME = "model.pt"
FORMAT_VERSION = 1
MAX_CHECKPOINT_BYTES = 64 << 30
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


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu",
                    keys: tuple[str, ...] = ()) -> dict[str, Any]:
    """Open a checkpoint without unpickling arbitrary objects (torch's weights-only loader);
    a file that is not one, or lacks one of `keys`, is one DataFormatError line naming it."""
    path = Path(path)
    regular_file_size(path, "checkpoint", MAX_CHECKPOINT_BYTES)  # not a FIFO, a folder, ...
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch raises UnpicklingError, RuntimeError, ...
        raise DataFormatError(f"{path}: refused: {torch_load_reason(exc)}") from None
    if not isinstance(state, dict):
        raise DataFormatError(f"{path}: expected a dict of tensors, found {type(state).__name__}")
    missing = [k for k in keys if k not in state]
    if missing:
        raise DataFormatError(f"{path}: not a ualpr state file (lacks {', '.join(missing)})")
    return state


def torch_load_reason(exc: BaseException) -> str:
    """Why torch's weights-only loader refused a file, in a few words: not its six lines of
    advice to load the file with `weights_only=False` (which would run the file's code)."""
    text = re.sub(r"\x1b\[[0-9;]*m", "", str(exc))
    found = re.search(r"GLOBAL ([\w.]+)", text)
    if found:
        return f"it asks for {found.group(1)}, which a weights-only checkpoint may not hold"
    found = re.search(r"Unsupported operand (\d+)", text)
    if found:
        return f"not a torch checkpoint (pickle opcode {found.group(1)} is refused)"
    if isinstance(exc, EOFError) or not text.strip():
        return "empty or truncated file"
    if "zip archive" in text or "central directory" in text:
        return "corrupt or truncated checkpoint (its zip archive cannot be read)"
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    useful = [ln for ln in lines if "weights_only" not in ln and "documentation" not in ln
              and "trust" not in ln]
    return (useful[0] if useful else "not a loadable weights-only checkpoint")[:200]


def load_safetensors(path: str | Path, what: str = "weights") -> dict[str, torch.Tensor]:
    """A safetensors file's tensors; a missing, corrupt or truncated file is one line."""
    from safetensors.torch import load_file

    path = Path(path)
    regular_file_size(path, what, MAX_CHECKPOINT_BYTES)
    try:
        return load_file(str(path))
    except Exception as exc:  # noqa: BLE001 - safetensors' own error type, OSError, ...
        detail = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else ""
        detail = detail or type(exc).__name__
        raise DataFormatError(f"{path}: not a readable safetensors file ({detail})") from None


def apply_state(target: Any, state: Any, path: str | Path, what: str = "weights") -> None:
    """`target.load_state_dict(state)` for a module, optimiser or scheduler; a state that does
    not fit (other shapes, missing keys, wrong types) is one DataFormatError naming the file."""
    try:
        target.load_state_dict(state)
    except (RuntimeError, ValueError, KeyError, TypeError, IndexError, AttributeError) as exc:
        detail = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else ""
        raise DataFormatError(f"{path}: {what} do not fit ({detail or type(exc).__name__})"
                              ) from None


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
    apply_state(model, state.get("model", state), weights, f"weights for {cfg.model.name!r}")
    return model.to(device).eval()

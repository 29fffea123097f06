"""Run folders and their checkpoints, in one format that is safe to open.

Every training run (the base network, PPE's head, STUN's student, the distilled heads, packed
members) writes the same files: `RUN_DIR/checkpoints/epoch_NNN.{safetensors,json}` after each
epoch (everything a resume needs: the trained module's weights, the optimiser's and scheduler's
state, the objective's own state such as the sampler's batch size, the metric history), and
`RUN_DIR/model.safetensors` at the end. Tensors go to safetensors and everything else to JSON
(`encode_state` / `decode_state`), so opening a checkpoint never unpickles anything. The JSON
file is written last and marks the epoch complete; a run killed mid-save leaves the previous
epoch intact. Runs of earlier versions (`model.pt`, `epoch_NNN.pt`) still load for evaluation
(torch's weights-only loader); their checkpoints cannot be resumed.
"""

from __future__ import annotations

import json
import math
import re
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ualpr.errors import ConfigError, DataFormatError
from ualpr.fileio import atomic_path, regular_file_size, write_text_atomic
from ualpr.models import build_model
from ualpr.training.config import TrainConfig, load_config

CHECKPOINT_DIR = "checkpoints"
CONFIG_NAME = "config.yaml"
MODEL_NAME = "model.safetensors"
LEGACY_MODEL_NAME = "model.pt"  # runs of ualpr before the one checkpoint format
FORMAT_VERSION = 2
MAX_CHECKPOINT_BYTES = 64 << 30
MAX_STATE_JSON_BYTES = 256 << 20
_EPOCH_RE = re.compile(r"epoch_(\d{3,})\.json$")
_LEGACY_EPOCH_RE = re.compile(r"epoch_(\d{3,})\.pt$")


def checkpoint_path(run_dir: str | Path, epoch: int) -> Path:
    """The stem of epoch `epoch`'s checkpoint: `<stem>.safetensors` and `<stem>.json`."""
    return Path(run_dir) / CHECKPOINT_DIR / f"epoch_{epoch:03d}"


def list_checkpoints(run_dir: str | Path) -> list[tuple[int, Path]]:
    """(epoch, stem) of every complete checkpoint (its JSON written), oldest first."""
    folder = Path(run_dir) / CHECKPOINT_DIR
    if not folder.is_dir():
        return []
    found = [(int(m.group(1)), p.with_suffix("")) for p in folder.iterdir()
             if (m := _EPOCH_RE.match(p.name)) and p.with_suffix(".safetensors").is_file()]
    return sorted(found)


def legacy_checkpoints(run_dir: str | Path) -> list[Path]:
    """Epoch checkpoints of an earlier ualpr (`epoch_NNN.pt`): evaluable, not resumable."""
    folder = Path(run_dir) / CHECKPOINT_DIR
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.iterdir() if _LEGACY_EPOCH_RE.match(p.name))


# --------------------------------------------------------------------------- the state codec
def encode_state(state: Any) -> tuple[dict[str, torch.Tensor], Any]:
    """Tensors (by a path key) and a JSON-able skeleton that refers to them.

    Beyond JSON's types, tuples, `collections.Counter`, dicts with non-string keys and
    non-finite floats are tagged, so an optimiser's or scheduler's `state_dict()` comes back
    exactly as it went in."""
    tensors: dict[str, torch.Tensor] = {}

    def enc(x: Any, path: str) -> Any:
        if isinstance(x, torch.Tensor):
            tensors[path] = x.detach().cpu().contiguous().clone()
            return {"__tensor__": path}
        if isinstance(x, Counter):
            return {"__counter__": [[enc(k, f"{path}/k{i}"), enc(v, f"{path}/v{i}")]
                                    for i, (k, v) in enumerate(x.items())]}
        if isinstance(x, dict):
            if all(isinstance(k, str) and not k.startswith("__") for k in x):
                return {k: enc(v, f"{path}/{k}") for k, v in x.items()}
            return {"__items__": [[enc(k, f"{path}/k{i}"), enc(v, f"{path}/v{i}")]
                                  for i, (k, v) in enumerate(x.items())]}
        if isinstance(x, tuple):
            return {"__tuple__": [enc(v, f"{path}/{i}") for i, v in enumerate(x)]}
        if isinstance(x, list):
            return [enc(v, f"{path}/{i}") for i, v in enumerate(x)]
        if isinstance(x, float) and not math.isfinite(x):
            return {"__float__": repr(x)}
        if x is None or isinstance(x, (bool, int, float, str)):
            return x
        if isinstance(x, (np.integer, np.floating)):
            return enc(x.item(), path)
        raise TypeError(f"cannot store a {type(x).__name__} in a checkpoint ({path})")

    return tensors, enc(state, "state")


def decode_state(skeleton: Any, tensors: dict[str, torch.Tensor], where: str) -> Any:
    """The inverse of `encode_state`; anything that is not its output is a DataFormatError."""
    def dec(x: Any) -> Any:
        if isinstance(x, list):
            return [dec(v) for v in x]
        if not isinstance(x, dict):
            return x
        if len(x) == 1:
            (tag, value), = x.items()
            if tag == "__tensor__":
                if value not in tensors:
                    raise DataFormatError(f"{where}: refers to a missing tensor {value!r}")
                return tensors[value]
            if tag == "__tuple__":
                return tuple(dec(v) for v in value)
            if tag in ("__counter__", "__items__"):
                pairs = [(dec(k), dec(v)) for k, v in value]
                return Counter(dict(pairs)) if tag == "__counter__" else dict(pairs)
            if tag == "__float__":
                return float(value)
        return {k: dec(v) for k, v in x.items()}

    try:
        return dec(skeleton)
    except (TypeError, ValueError) as exc:
        raise DataFormatError(f"{where}: not a ualpr checkpoint state ({exc})") from None


def save_state(stem: str | Path, state: dict[str, Any]) -> None:
    """`<stem>.safetensors` (the tensors) then `<stem>.json` (the rest; written last, it marks
    the state complete), each atomically."""
    from safetensors.torch import save_file

    stem = Path(stem)
    tensors, skeleton = encode_state({"format": FORMAT_VERSION, **state})
    with atomic_path(stem.with_suffix(".safetensors")) as tmp:
        save_file(tensors, str(tmp))
    write_text_atomic(stem.with_suffix(".json"), json.dumps(skeleton) + "\n")


def load_state(stem: str | Path, device: str | torch.device = "cpu",
               keys: tuple[str, ...] = ()) -> dict[str, Any]:
    """A state written by `save_state`; a missing, corrupt or foreign one (or one lacking
    `keys`) is one DataFormatError line naming the file."""
    stem = Path(stem)
    meta = stem.with_suffix(".json")
    regular_file_size(meta, "checkpoint state", MAX_STATE_JSON_BYTES)
    try:
        skeleton = json.loads(meta.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise DataFormatError(f"{meta}: not a readable checkpoint state ({exc})") from None
    tensors = {k: v.to(device) for k, v in
               load_safetensors(stem.with_suffix(".safetensors"), "checkpoint").items()}
    state = decode_state(skeleton, tensors, str(meta))
    if not isinstance(state, dict) or state.get("format") != FORMAT_VERSION:
        raise DataFormatError(f"{meta}: not a checkpoint of this ualpr (format "
                              f"{state.get('format') if isinstance(state, dict) else '?'}, "
                              f"expected {FORMAT_VERSION})")
    missing = [k for k in keys if k not in state]
    if missing:
        raise DataFormatError(f"{meta}: not a ualpr state file (lacks {', '.join(missing)})")
    return state


def save_weights(path: str | Path, module: nn.Module) -> None:
    """A module's final weights as safetensors, atomically."""
    from safetensors.torch import save_file

    with atomic_path(path) as tmp:
        save_file({k: v.detach().cpu().contiguous().clone()
                   for k, v in module.state_dict().items()}, str(tmp))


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
    for _, stem in list_checkpoints(run_dir)[:-keep]:
        stem.with_suffix(".json").unlink(missing_ok=True)  # first: the epoch is no longer whole
        stem.with_suffix(".safetensors").unlink(missing_ok=True)


def load_weights(run_dir: str | Path, device: str | torch.device = "cpu",
                 name: str = MODEL_NAME, legacy: str | None = LEGACY_MODEL_NAME,
                 what: str = "weights") -> tuple[dict[str, torch.Tensor], Path]:
    """A run's final weights: `name` (safetensors), else the last epoch checkpoint, else a
    `legacy` weights file of an earlier ualpr (weights-only torch loader)."""
    run_dir = Path(run_dir)
    path = run_dir / name
    if path.is_file():
        return {k: v.to(device) for k, v in load_safetensors(path, what).items()}, path
    done = list_checkpoints(run_dir)
    if done:
        state = load_state(done[-1][1], device, keys=("model",))
        return state["model"], done[-1][1].with_suffix(".json")
    old = [run_dir / legacy] if legacy and (run_dir / legacy).is_file() else []
    old += legacy_checkpoints(run_dir)[-1:] if legacy else []
    if old:
        state = load_checkpoint(old[0], map_location=device)
        return state.get("model", state), old[0]
    raise DataFormatError(f"{run_dir}: no {name} and no epoch checkpoints")


def load_trained_model(
    run_dir: str | Path, device: str | torch.device = "cpu", checkpoint: str | Path | None = None,
) -> nn.Module:
    """The trained network of a run, in eval mode: built from `config.yaml`, weights from
    `model.safetensors` (or from `checkpoint`, an epoch checkpoint's stem or a weights file)."""
    run_dir = Path(run_dir)
    config_path = run_dir / CONFIG_NAME
    if not config_path.is_file():
        raise ConfigError(f"{run_dir}: not a training run (no {CONFIG_NAME})")
    cfg: TrainConfig = load_config(config_path)
    model = build_model(cfg.model.name, **cfg.model.kwargs)
    if checkpoint is None:
        weights, path = load_weights(run_dir, device, what=f"weights for {cfg.model.name!r}")
    else:
        path = Path(checkpoint)
        if path.suffix == ".safetensors":
            weights = load_safetensors(path)
        elif path.suffix == ".pt":
            state = load_checkpoint(path, map_location=device)
            weights = state.get("model", state)
        else:
            weights = load_state(path.with_suffix(""), device, keys=("model",))["model"]
    apply_state(model, weights, path, f"weights for {cfg.model.name!r}")
    return model.to(device).eval()

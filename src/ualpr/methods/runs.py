"""Run folders as methods see them: load a trained network, train one, record what a run is.

A standard, dropout or ensemble-member run is a training run folder of `ualpr train` (config,
checkpoints, `load_trained_model`). PPE and STUN runs add a `method.json` naming the method and
the teacher run they were trained from, next to their own weights.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from ualpr.errors import ConfigError, DataFormatError, UalprError
from ualpr.fileio import atomic_path, read_json, write_text_atomic

METHOD_JSON = "method.json"
STUDENT_WEIGHTS = "student.safetensors"


@dataclass
class NoTrainOptions:
    """The `train:` section of a method that trains a plain network (no options of its own)."""


def single_run(name: str, runs: Sequence[Path]) -> Path:
    if len(runs) != 1:
        raise ConfigError(f"method {name!r} takes exactly one run folder, got {len(runs)}")
    return Path(runs[0])


def load_network(run: str | Path) -> nn.Module:
    """The trained network of a standard training run, in eval mode, on the CPU."""
    from ualpr.training import load_trained_model

    run = Path(run)
    if not run.is_dir():
        raise UalprError(f"{run}: run folder not found")
    return load_trained_model(run, device="cpu").eval()


def train_network(
    request: Any, out: Path, seed_offset: int = 0,
    model_overrides: Mapping[str, Any] | None = None,
) -> Path:
    """Train one base network with the standard trainer into `out`; return `out`.

    The base config is `request.config` with the seed (`request.seed`, else the config's, plus
    `seed_offset`) and the device replaced, and
    `model_overrides` merged into `model.kwargs` (a dropout rate). With `request.resume`, a run
    that has begun continues and one that has not starts, so `--resume` can be given to every
    ensemble member job alike.
    """
    from ualpr.training import load_config, train
    from ualpr.training.checkpoints import CONFIG_NAME

    if request.config is None:
        raise ConfigError("this method trains a network: pass --config (a training config)")
    cfg = load_config(request.config)
    kwargs = {**cfg.model.kwargs, **dict(model_overrides or {})}
    seed = (cfg.seed if request.seed is None else request.seed) + seed_offset
    update: dict[str, Any] = {"seed": seed,
                              "model": cfg.model.model_copy(update={"kwargs": kwargs})}
    if request.device is not None:
        update["device"] = request.device
    cfg = cfg.model_copy(update=update)
    out = Path(out)
    resume = bool(request.resume) and (out / CONFIG_NAME).is_file()
    train(cfg, request.data, out, resume=resume, progress=request.progress)
    return out


def write_method_json(run: Path, record: Mapping[str, Any]) -> None:
    write_text_atomic(run / METHOD_JSON, json.dumps(dict(record), indent=2, sort_keys=True) + "\n")


def read_method_json(run: Path, expected: str,
                     fields: Mapping[str, type | tuple[type, ...]] | None = None) -> dict[str, Any]:
    """The record of a PPE / STUN / distilled run; an error that says what the folder is when
    it is not one, and one line naming the file when a field of `fields` ({name: type}) is
    missing or of another type (a record edited by hand, or a stranger's)."""
    path = Path(run) / METHOD_JSON
    if not path.is_file() and not path.is_dir():
        raise UalprError(f"{run}: not a {expected!r} run (no {METHOD_JSON}); train one with "
                         f"`ualpr train --method {expected} --teacher RUN ...`")
    record = read_json(path, "method record")
    if record.get("method") != expected:
        raise UalprError(f"{run}: a {_shown(record.get('method'))} run, not a {expected!r} run")
    for name, kind in (fields or {}).items():
        value = record.get(name)
        ok = isinstance(value, kind) and not (isinstance(value, bool) and kind in (int, float))
        if isinstance(value, int) and not isinstance(value, bool) and kind is int:
            ok = 0 < value < 1 << 31
        if not ok:
            raise DataFormatError(f"{path}: field {name!r} is {_shown(value)}, not a valid "
                                  f"{getattr(kind, '__name__', kind)}")
    return record


def _shown(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:60] + "..."


def find_training_set(data: str | Path, teacher: str | Path | None = None) -> Any:
    """The training tuples a method trains on: the teacher run's `data.training_set` in `data`
    (the same tuples the teacher saw), else the folder's only `training_queries_*.pickle`."""
    from ualpr.data.sets import load_training_set

    data = Path(data)
    if teacher is not None and (Path(teacher) / "config.yaml").is_file():
        from ualpr.training import load_config
        from ualpr.training.trainer import open_training_set

        return open_training_set(load_config(Path(teacher) / "config.yaml"), data)
    if data.is_file():
        return load_training_set(data)
    found = sorted(data.glob("training_queries_*.pickle"))
    if not found:
        raise UalprError(f"{data}: no training_queries_*.pickle (the training tuples) found")
    if len(found) > 1:
        raise UalprError(f"{data}: several training pickles ({', '.join(p.name for p in found)});"
                         " pass the one to use")
    return load_training_set(found[0])


def refuse_to_overwrite(out: Path, resume: bool) -> None:
    """A method run folder that holds results is continued only with --resume."""
    if resume or not Path(out).is_dir():
        return
    held = [p.name for p in Path(out).iterdir() if p.name != "descriptor_cache"]
    if held:
        raise ConfigError(f"--out {out}: already holds a run ({', '.join(sorted(held)[:3])}); "
                          "pass --resume to continue it or choose another folder")


# --------------------------------------------------------------------------- student runs
# STUN and the distilled ensemble train a whole student network, epoch by epoch: a state file
# after each epoch makes the run resumable, and the finished student is written as safetensors
# next to its `method.json`.


def resume_student(
    state_path: Path, student: nn.Module, optim: torch.optim.Optimizer,
    device: str | torch.device, resume: bool,
) -> list[float]:
    """The per-epoch losses of the epochs already trained, with the student and the optimiser
    restored to the end of the last one; [] for a fresh start."""
    from ualpr.training.checkpoints import apply_state, load_checkpoint

    if not (resume and state_path.exists()):
        return []
    state = load_checkpoint(state_path, device, keys=("student", "optim", "log"))
    apply_state(student, state["student"], state_path, "the student's weights")
    apply_state(optim, state["optim"], state_path, "the optimiser's state")
    log = state["log"]
    if not (isinstance(log, torch.Tensor) and log.dtype.is_floating_point and log.dim() <= 1):
        raise DataFormatError(f"{state_path}: 'log' is not a tensor of epoch losses")
    return [float(v) for v in log.reshape(-1)]


def save_student_state(state_path: Path, student: nn.Module, optim: torch.optim.Optimizer,
                       log: Sequence[float]) -> None:
    """The state after epoch `len(log)`, replaced atomically (a kill leaves the previous one)."""
    with atomic_path(state_path) as tmp:
        torch.save({"student": student.state_dict(), "optim": optim.state_dict(),
                    "epoch": len(log), "log": torch.tensor(list(log), dtype=torch.float64)}, tmp)


def finish_student(out: Path, student: nn.Module, record: dict[str, Any],
                   log: Sequence[float]) -> None:
    """Write the trained student's weights, then mark the run's record complete."""
    from safetensors.torch import save_file

    with atomic_path(Path(out) / STUDENT_WEIGHTS) as tmp:
        save_file({k: v.detach().cpu().contiguous() for k, v in student.state_dict().items()},
                  str(tmp))
    record.update(complete=True, log=[{"epoch": i + 1, "loss": v} for i, v in enumerate(log)])
    write_method_json(Path(out), record)


def load_student_weights(run: Path, student: nn.Module) -> nn.Module:
    """`student` with the weights of the finished run `run`, in eval mode."""
    from ualpr.training.checkpoints import apply_state, load_safetensors

    path = Path(run) / STUDENT_WEIGHTS
    apply_state(student, load_safetensors(path, "student weights"), path,
                "not this run's student weights: they")
    return student.eval()

"""Run folders as methods see them: load a trained network, train one, record what a run is.

A standard, dropout or ensemble-member run is a training run folder of `ualpr train` (config,
checkpoints, `load_trained_model`). PPE and STUN runs add a `method.json` naming the method and
the teacher run they were trained from, next to their own weights. Those links are absolute
paths, or paths relative to the run folder in a copy made by `copy_runs` (a map bundle).
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ualpr.errors import ConfigError, DataFormatError, UalprError
from ualpr.fileio import read_json, write_text_atomic

METHOD_JSON = "method.json"
LINK_FIELDS = ("teacher", "members")  # method.json fields that name other run folders
# not needed to evaluate a run (a learned run's fold networks and training evidence included)
COPY_SKIPS = ("checkpoints", "tensorboard", ".tmp-*", "folds", "evidence.npz")
STUDENT_WEIGHTS = "student.safetensors"  # the students of an earlier ualpr (now model.safetensors)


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
    loss_overrides: Mapping[str, Any] | None = None,
) -> Path:
    """Train one base network with the standard trainer into `out`; return `out`.

    The base config is `request.config` with the seed (`request.seed`, else the config's, plus
    `seed_offset`) and the device replaced, `model_overrides` merged into `model.kwargs` (a
    dropout rate, a packed width) and `loss_overrides` into `loss` (a packed ensemble's
    `members`, one loss each). With `request.resume`, a run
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
                              "model": cfg.model.model_copy(update={"kwargs": kwargs}),
                              "loss": cfg.loss.model_copy(update=dict(loss_overrides or {}))}
    if request.device is not None:
        update["device"] = request.device
    cfg = cfg.model_copy(update=update)
    out = Path(out)
    resume = bool(request.resume) and (out / CONFIG_NAME).is_file()
    # the progress bar names the run ("ensemble/member_2", "folds/fold_0"), not only the epoch
    label = "/".join(out.resolve().parts[-2:])
    train(cfg, request.data, out, resume=resume, progress=request.progress, label=label)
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


# --------------------------------------------------------------------------- method runs
# PPE, STUN and the distilled ensemble train through the one training loop
# (`ualpr.training.loop.fit`): its checkpoints make them resumable, its `model.safetensors`
# holds what they trained (a head, a student), and `method.json` names the method, its teacher
# and, once training has finished, `complete: true` and the per-epoch losses.


def train_method_run(out: Path, module: nn.Module, objective: Any, schedule: Any,
                     record: dict[str, Any], *, seed: int, resume: bool, progress: bool,
                     desc: str) -> None:
    """Train `module` on `objective` into the method run `out`: `method.json` first
    (incomplete), the loop, then the record marked complete with the per-epoch losses (the
    main process writes it, as it writes everything else of the run)."""
    from ualpr.training.loop import fit

    main = objective.ctx.is_main
    if main:
        write_method_json(out, {**record, "complete": False})
    history = fit(module, objective, out, schedule, seed=seed, resume=resume,
                  progress=progress, desc=desc)
    record.update(complete=True, log=[{"epoch": int(r["epoch"]), "loss": r.get("loss")}
                                      for r in history])
    if main:
        write_method_json(out, record)


def load_run_weights(run: Path, module: nn.Module, what: str, legacy: str) -> nn.Module:
    """`module` with the trained weights of the finished method run `run` (its
    `model.safetensors`, or the `legacy` file of an earlier ualpr), in eval mode."""
    from ualpr.training.checkpoints import MODEL_NAME, apply_state, load_safetensors

    path = Path(run) / MODEL_NAME
    if not path.is_file() and (Path(run) / legacy).is_file():
        path = Path(run) / legacy
    apply_state(module, load_safetensors(path, what), path, f"not this run's {what}: they")
    return module.eval()


class TrainingClouds:
    """The training clouds a student learns on, as STUN and the distilled ensemble do: a new
    order every epoch (from (seed, epoch)), batches of `batch_size` (a last single cloud is
    skipped: batch norm cannot train on one), this process's share of each, and the teacher
    run's augmentation (the same clouds go to the teacher and the student), drawn for each
    cloud's place in the whole batch, so a share is augmented as in one process."""

    def __init__(self, dataset: Any, batch_size: int, seed: int, augment: Any,
                 ctx: Any) -> None:
        self.dataset, self.batch_size, self.seed = dataset, batch_size, seed
        self.augment, self.ctx = augment, ctx

    def batches(self, epoch: int) -> list[np.ndarray]:
        """Epoch `epoch`'s global batches of cloud indices (epochs count from 1)."""
        order = np.random.default_rng([self.seed, epoch - 1]).permutation(len(self.dataset))
        out = []
        for s in range(0, len(order), self.batch_size):
            idx = order[s:s + self.batch_size]
            if len(idx) >= 2:
                out.append(idx)
        return out

    def clouds(self, batch: np.ndarray, epoch: int, step: int) -> torch.Tensor:
        """This process's share of a global batch's augmented clouds, on the training device."""
        from ualpr.training.loop import share_slice

        part = share_slice(len(batch), self.ctx)
        clouds = torch.stack([self.dataset[int(i)][0] for i in batch[part]])
        return self.augment(clouds, epoch - 1, step, offset=part.start).to(self.ctx.device)


# --------------------------------------------------------------------------- links and copies
def linked_run(run: str | Path, value: str) -> Path:
    """A run folder named in `run`'s method.json: absolute, or relative to `run`."""
    path = Path(value)
    return path if path.is_absolute() else Path(run) / path


def _links(run: Path) -> dict[str, list[Path]]:
    """The run folders `run`'s method.json names, per field (empty for a training run)."""
    path = run / METHOD_JSON
    if not path.is_file():
        return {}
    record = read_json(path, "method record")
    out = {}
    for name in LINK_FIELDS:
        value = record.get(name)
        values = value if isinstance(value, list) else [value] if isinstance(value, str) else []
        out[name] = [linked_run(run, v) for v in values if isinstance(v, str)]
    return out


def run_recipe(run: str | Path, _depth: int = 0) -> Any:
    """The input recipe (`ualpr.data.recipe.InputRecipe`) of a run: its own `recipe.json`, else
    its first ensemble member's, else that of the run its method.json names (a PPE head, a STUN
    student and a distilled student see the clouds their teacher was trained on)."""
    from ualpr.data.recipe import read_recipe, unknown_recipe

    run = Path(run)
    recipe = read_recipe(run)
    if recipe is not None:
        return recipe
    members = sorted((p for p in run.glob("member_*") if p.is_dir()),
                     key=lambda p: (len(p.name), p.name))
    linked = [p for paths in _links(run).values() for p in paths[:1]]
    for nxt in (members[:1] or linked)[:1]:
        if _depth < 8:
            return run_recipe(nxt, _depth + 1)
    return unknown_recipe(f"{run}: no recipe.json (trained before ualpr recorded recipes, or "
                          "on submaps made elsewhere)")


def copy_runs(runs: Sequence[str | Path], dest: str | Path) -> list[Path]:
    """Copy run folders, and every run their method.json names, under `dest` (`run_0`,
    `run_1`, ... and `linked_0`, ...), rewriting the links as relative paths, so the copy works
    wherever `dest` is moved. Checkpoints and logs are left out. Returns the copies of `runs`."""
    dest = Path(dest)
    copied: dict[Path, Path] = {}

    def copy(run: Path, name: str) -> Path:
        run = run.resolve()
        if run in copied:
            return copied[run]
        if not run.is_dir():
            raise UalprError(f"{run}: run folder not found")
        target = dest / name
        shutil.copytree(run, target, ignore=shutil.ignore_patterns(*COPY_SKIPS))
        copied[run] = target
        links = _links(run)
        if any(links.values()):
            path = target / METHOD_JSON
            record = read_json(path, "method record")
            for field, paths in links.items():
                rel = [os.path.relpath(copy(p, f"linked_{len(copied)}"), target) for p in paths]
                if isinstance(record.get(field), list):
                    record[field] = rel
                elif rel:
                    record[field] = rel[0]
            write_method_json(target, record)
        return target

    return [copy(Path(r), f"run_{i}") for i, r in enumerate(runs)]

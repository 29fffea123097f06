"""`ualpr train --method NAME`: train whatever a method needs, through the method's own class.

Standard, MC Dropout and ensemble members go through the standard trainer (a dropout rate or a
seed changed); PPE and STUN start from a trained standard run (`--teacher`). Which is which is
the method class's business (`Method.train_runs`), so this module has no per-method branches.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ualpr.cli.options import index
from ualpr.fileio import remove_stale_temps
from ualpr.methods import load_method_config
from ualpr.methods.base import TrainRequest
from ualpr.reproducibility import prepare_cpu_math


def add_method_arguments(parser: argparse.ArgumentParser) -> None:
    """The options `ualpr train` gains for methods (kept here so the trainer's CLI stays small)."""
    parser.add_argument("--method", default=None, metavar="NAME|YAML",
                        help="train for an uncertainty method: a name (standard, ppe, stun, "
                             "dropout, ensemble) or a configs/methods/*.yaml file")
    parser.add_argument("--teacher", default=None, metavar="RUN_DIR",
                        help="ppe / stun: the trained standard run to start from")
    parser.add_argument("--member", type=index, default=None, metavar="I",
                        help="ensemble: train only member I (into RUN_DIR/member_I)")


def train_method(spec: str | Path, request: TrainRequest) -> list[Path]:
    """Train method `spec` (a name or a method YAML); return the run folder(s) written."""
    prepare_cpu_math()
    config = load_method_config(spec)
    remove_stale_temps(request.out)  # what a killed run was writing when it died
    if not request.method_train:
        request.method_train = config.train
    return config.cls.train_runs(request)


def run_train_command(args: argparse.Namespace) -> int:
    """The handler of `ualpr train --method ...`."""
    request = TrainRequest(
        data=Path(args.data), out=Path(args.out),
        config=Path(args.config) if args.config else None,
        teacher=Path(args.teacher) if args.teacher else None,
        member=args.member,
        seed=args.seed,
        resume=args.resume, device=args.device, progress=not args.no_progress,
    )
    runs = train_method(args.method, request)
    for run in runs:
        print(f"trained run: {run}")
    return 0

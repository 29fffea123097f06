"""`ualpr train`: train a network on a benchmark folder's training tuples.

Single process: `ualpr train --config minkloc3d_smoke --data DIR --out RUN` (a shipped config
by name, or a YAML path). Several processes (DDP): `torchrun --nproc-per-node 2 -m ualpr train
...` (same arguments).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ualpr.cli.options import (
    HelpFormatter,
    add_device_option,
    add_out_option,
    add_quiet_option,
    config_file,
    examples,
    index,
    output_held,
    seed,
)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "train", help="train a place-recognition network",
        description="Train a network (config: configs/train/*.yaml) on DIR's training tuples. "
                    "Writes RUN_DIR/config.yaml, checkpoints/epoch_NNN.pt, metrics.csv, model.pt.",
        formatter_class=HelpFormatter,
        epilog=examples(
            "ualpr train --config minkloc3d_smoke --data data/smoke --out runs/standard",
            "ualpr train --method ensemble --config minkloc3d --data DIR --out runs/ensemble "
            "--seed 1",
            "ualpr train --method ppe --teacher runs/standard --data DIR --out runs/ppe",
            "torchrun --nproc-per-node 2 -m ualpr train --config minkloc3d --data DIR --out RUN"),
    )
    p.add_argument("--config", type=config_file("train"), default=None, metavar="NAME|FILE",
                   help="training config: a shipped one by name (e.g. minkloc3d, "
                        "minkloc3d_smoke; found from any folder) or the path of a YAML file; "
                        "required unless --method needs none (ppe, stun)")
    p.add_argument("--data", required=True, metavar="DIR",
                   help="benchmark folder holding training_queries_<name>.pickle")
    add_out_option(p, "run folder to write", metavar="RUN_DIR")
    p.add_argument("--seed", type=seed, default=None, help="override the config's seed")
    add_device_option(p, default=None, what="training and its networks")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in RUN_DIR from its last checkpoint")
    add_quiet_option(p, "progress bar")
    p.add_argument("--method", default=None, metavar="NAME|YAML",
                   help="train for an uncertainty method: a name (standard, ppe, stun, "
                        "dropout, ensemble, ...) or a configs/methods/*.yaml file")
    p.add_argument("--teacher", default=None, metavar="RUN_DIR",
                   help="ppe / stun: the trained standard run to start from (distilled: the "
                        "ensemble run)")
    p.add_argument("--member", type=index, default=None, metavar="I",
                   help="ensemble: train only member I (into RUN_DIR/member_I)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from ualpr.devices import resolve_device
    from ualpr.errors import ConfigError
    from ualpr.fileio import check_output_dir

    if args.device is not None:  # a missing GPU is refused before any work (else: the config's,
        resolve_device(args.device)  # resolved with the process's rank when training starts)
    check_output_dir(args.out)
    if args.method is None and args.config is None:
        raise ConfigError("--config is required (a training config: a shipped name or a YAML "
                          "file, configs/train/*.yaml)")
    if args.resume and not _started(args.out):
        print(f"ualpr train: --resume: {args.out} holds no checkpoint to resume; training from "
              "scratch", file=sys.stderr)
    with output_held(_written(args), "ualpr train"):
        return _train(args)


def _written(args: argparse.Namespace) -> Path:
    """The folder this process trains into: one member's with --member, so a cluster's member
    jobs share their ensemble's --out while two jobs of one member do not."""
    if args.member is None:
        return args.out
    from ualpr.methods.ensemble import member_dir

    return member_dir(args.out, args.member)


def _started(out: Path) -> bool:
    """Whether a run folder (or one of its members) holds a checkpoint or trained weights."""
    return out.is_dir() and any(True for pattern in ("checkpoints/epoch_*.json",
                                                     "model.safetensors", "model.pt")
                                for _ in out.rglob(pattern))


def _train(args: argparse.Namespace) -> int:
    from ualpr.training.trainer import train_from_files

    if args.method is not None:
        from ualpr.methods.base import TrainRequest
        from ualpr.methods.train import train_method

        request = TrainRequest(
            data=Path(args.data), out=Path(args.out),
            config=Path(args.config) if args.config else None,
            teacher=Path(args.teacher) if args.teacher else None, member=args.member,
            seed=args.seed, resume=args.resume, device=args.device,
            progress=not args.quiet)
        for run in train_method(args.method, request):
            print(f"trained run: {run}")
        return 0
    final = train_from_files(args.config, args.data, args.out, seed=args.seed,
                             device=args.device, resume=args.resume,
                             progress=not args.quiet)
    print(f"trained weights: {final}")
    return 0

"""`ualpr generate`: write procedural lidar worlds as a benchmark folder (see docs/worlds.md)."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from ualpr.cli.options import count


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "generate", help="generate procedural lidar worlds in the Oxford / MulRan formats",
        description="Generate procedural lidar worlds (configs/worlds/*.yaml) into DIR. "
                    "Re-running resumes: complete submaps are kept; CSVs, pickles and "
                    "benchmark.json are written last.",
    )
    p.add_argument("--config", required=True, type=Path, help="worlds config (YAML)")
    p.add_argument("--out", required=True, type=Path, help="output benchmark folder")
    p.add_argument("--preview", action="store_true",
                   help="also write PNG maps and submap views to DIR/preview/")
    p.add_argument("--workers", type=count, default=2, help="processes (default 2)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ualpr.data.synthetic.config import load_config
    from ualpr.data.synthetic.generate import generate
    from ualpr.fileio import check_output_dir

    check_output_dir(args.out)
    config = load_config(args.config)
    start = time.perf_counter()
    summary = generate(config, args.out, workers=args.workers,
                       progress=not args.no_progress and sys.stderr.isatty(),
                       preview=args.preview)
    n = sum(e["count"] for env in summary["environments"] for e in env["runs"])
    print(f"{args.out}: {len(summary['environments'])} environments, {n} submaps, "
          f"{len(summary['sets'])} sets in {time.perf_counter() - start:.1f} s")
    return 0

"""`ualpr benchmark --config NAME|FILE --out DIR`: the whole benchmark, resumable."""

from __future__ import annotations

import argparse

from ualpr.cli.options import (
    HelpFormatter,
    add_device_option,
    add_quiet_option,
    config_file,
    examples,
    seed,
)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "benchmark", help="generate worlds, train, evaluate every method, write the report",
        description="Run the benchmark end to end. Re-running skips finished steps; a killed "
                    "run resumes where it stopped.",
        formatter_class=HelpFormatter,
        epilog=examples(
            "ualpr benchmark --config demo --out runs/demo",
            "ualpr benchmark --config smoke --out runs/smoke -q",
            "ualpr benchmark --config my_benchmark.yaml --seed 1 --device cuda --out runs/s1"))
    p.add_argument("--config", type=config_file("benchmark"), default="demo", metavar="NAME|FILE",
                   help="a shipped benchmark config by name (demo, smoke, paper; found from any "
                        "folder) or the path of a YAML file")
    p.add_argument("--out", required=True, help="output folder (data, runs, results, report)")
    p.add_argument("--seed", type=seed, default=None,
                   help="train with this seed instead of the config's (one --out per seed; "
                        "`ualpr combine` averages them)")
    add_device_option(p, default=None, what="training, evaluation and the run-time table")
    add_quiet_option(p)
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from ualpr.benchmark.runner import run_benchmark
    from ualpr.devices import resolve_device
    from ualpr.fileio import check_output_dir

    if args.device is not None:  # a missing GPU is refused before any work (the config's
        resolve_device(args.device)  # device is, once the config is read)
    check_output_dir(args.out)
    report = run_benchmark(args.config, args.out, progress=not args.quiet, seed=args.seed,
                           device=args.device)
    print(f"report: {report} (and {report.with_suffix('.html')})")
    return 0

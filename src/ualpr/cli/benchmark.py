"""`ualpr benchmark --config NAME|FILE --out DIR`: the whole benchmark, resumable."""

from __future__ import annotations

import argparse
import os
from typing import Any

from ualpr.cli.options import (
    HelpFormatter,
    add_device_option,
    add_quiet_option,
    config_file,
    examples,
    key_value,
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
            "ualpr benchmark --config smoke --set runtime.queries=5 --set seed=3 --out runs/s3",
            "ualpr benchmark --config paper --data-root /data/lpr --out runs/paper",
            "ualpr benchmark --config hku --extra-data real/hku --out runs/hku",
            "ualpr benchmark --config my_benchmark.yaml --seed 1 --device cuda --out runs/s1"))
    p.add_argument("--config", type=config_file("benchmark"), default="demo", metavar="NAME|FILE",
                   help="a shipped benchmark config by name (demo, smoke, paper, generalist, "
                        "hku; found from any folder) or the path of a YAML file")
    p.add_argument("--out", required=True, help="output folder (data, runs, results, report)")
    p.add_argument("--set", dest="overrides", type=key_value, action="append", default=None,
                   metavar="KEY=VALUE",
                   help="change one value of the config without editing it: a dotted key and a "
                        "YAML value, e.g. runtime.queries=50 (repeatable; saved in "
                        "OUT/benchmark_config.yaml; relative paths are relative to the config "
                        "file)")
    p.add_argument("--data-root", metavar="DIR",
                   help="an existing benchmark folder to use instead of the config's data "
                        "(sets data.root, drops data.worlds)")
    p.add_argument("--extra-data", nargs="+", metavar="DIR", default=None,
                   help="folders of more evaluation sets, e.g. real recordings `ualpr prepare` "
                        "made (sets data.extra; the config's test_on names the sets)")
    p.add_argument("--seed", type=seed, default=None,
                   help="train with this seed instead of the config's (one --out per seed; "
                        "`ualpr combine` averages them)")
    add_device_option(p, default=None, what="training, evaluation and the run-time table")
    add_quiet_option(p)
    p.set_defaults(func=_run)


def overrides_of(args: argparse.Namespace) -> list[tuple[str, Any]]:
    """The config changes the command line asks for: `--data-root` (made absolute, since it is
    typed relative to the working folder, not to the config file), then every `--set`."""
    changes: list[tuple[str, Any]] = []
    if args.data_root is not None:
        changes += [("data.root", os.path.abspath(args.data_root)), ("data.worlds", None)]
    if args.extra_data is not None:
        changes.append(("data.extra", [os.path.abspath(d) for d in args.extra_data]))
    return changes + list(args.overrides or [])


def _run(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from ualpr.benchmark.console import headline, logged_console
    from ualpr.benchmark.runner import run_benchmark
    from ualpr.devices import resolve_device
    from ualpr.fileio import check_output_dir

    if args.device is not None:  # a missing GPU is refused before any work (the config's
        resolve_device(args.device)  # device is, once the config is read)
    check_output_dir(args.out)
    with logged_console(Path(args.out) / "benchmark.log"):
        report = run_benchmark(args.config, args.out, progress=not args.quiet, seed=args.seed,
                               device=args.device, overrides=overrides_of(args))
        results = Path(args.out) / "results.json"
        if results.is_file():
            print(headline(json.loads(results.read_text(encoding="utf-8"))))
        print(f"report: {report} (and {report.with_suffix('.html')}); this console's log: "
              f"{Path(args.out) / 'benchmark.log'}")
    return 0

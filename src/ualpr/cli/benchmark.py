"""`ualpr benchmark --config NAME|FILE --out DIR`: the whole benchmark, resumable."""

from __future__ import annotations

import argparse
import os
from typing import Any

from ualpr.cli.options import (
    HelpFormatter,
    add_device_option,
    add_out_option,
    add_quiet_option,
    config_file,
    examples,
    key_value,
    output_held,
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
            "ualpr benchmark --config my_benchmark.yaml --seed 1 --device cuda --out runs/s1",
            "ualpr benchmark --config smoke --set seed=2 --print-config"))
    p.add_argument("--config", type=config_file("benchmark"), default="demo", metavar="NAME|FILE",
                   help="a shipped benchmark config by name (demo, smoke, paper, generalist, "
                        "hku; found from any folder) or the path of a YAML file")
    add_out_option(p, "output folder (data, runs, results, report); required unless "
                      "--print-config", required=False)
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
    p.add_argument("--overwrite", action="store_true",
                   help="reuse an --out that holds the run of another configuration (not of "
                        "another seed): the steps whose inputs changed are redone")
    p.add_argument("--print-config", action="store_true",
                   help="print the resolved configuration (the file, --set, --data-root, "
                        "--extra-data, --seed, --device) and exit")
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

    from ualpr.benchmark.console import headline, logged_console
    from ualpr.benchmark.runner import BenchmarkRunner, config_text, resolve_config
    from ualpr.devices import resolve_device
    from ualpr.errors import ConfigError
    from ualpr.fileio import check_output_dir

    if args.print_config:
        print(config_text(resolve_config(args.config, overrides_of(args), args.seed,
                                         args.device)), end="")
        return 0
    if args.out is None:
        raise ConfigError("the following arguments are required: -o/--out (unless "
                          "--print-config)")
    if args.device is not None:  # a missing GPU is refused before any work (the config's
        resolve_device(args.device)  # device is, once the config is read)
    check_output_dir(args.out)
    cfg = resolve_config(args.config, overrides_of(args), args.seed, args.device)
    runner = BenchmarkRunner(cfg, args.out, progress=not args.quiet, overwrite=args.overwrite)
    runner.preflight()  # refused here, nothing is created; checked again under the lock
    with output_held(args.out, "ualpr benchmark"), logged_console(args.out / "benchmark.log"):
        report = runner.run()
        results = args.out / "results.json"
        if results.is_file():
            print(headline(json.loads(results.read_text(encoding="utf-8"))))
        print(f"report: {report} (and {report.with_suffix('.html')}); this console's log: "
              f"{args.out / 'benchmark.log'}")
    return 0

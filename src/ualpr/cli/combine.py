"""`ualpr combine OUT... --out DIR`: the benchmark's tables over seeds, with intervals."""

from __future__ import annotations

import argparse

from ualpr.cli.options import HelpFormatter, add_out_option, add_quiet_option, examples


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "combine", help="the tables of benchmark runs of different seeds, pooled",
        description="Pool the tables of benchmark output folders that differ only in their "
                    "seed (`ualpr benchmark --seed S --out OUT_S`): every cell becomes the "
                    "mean and the sample standard deviation over the runs; Tables I, I bis, "
                    "II, the differences and the cost-benefit table also get a 95% interval "
                    "that resamples seeds, then queries (so it includes the variation between "
                    "seeds), and ▲ / ▼ against Standard.",
        formatter_class=HelpFormatter,
        epilog=examples(
            "for s in 0 1 2; do ualpr benchmark --config demo --seed $s --out runs/demo_s$s; done",
            "ualpr combine runs/demo_s0 runs/demo_s1 runs/demo_s2 --out runs/demo_seeds"))
    p.add_argument("runs", nargs="+", metavar="RUN_OUT",
                   help="benchmark output folders (one per seed)")
    add_out_option(p, "folder for the combined tables")
    add_quiet_option(p, "summary line")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from ualpr.benchmark.combine import combine_runs
    from ualpr.errors import ConfigError
    from ualpr.fileio import check_output_dir, remove_stale_temps

    check_output_dir(args.out)
    same = next((r for r in args.runs if Path(r).resolve() == args.out.resolve()), None)
    if same is not None:
        raise ConfigError(f"--out {args.out}: is {same}, one of the runs to combine (its files "
                          "would be mixed with the combined ones); give another folder")
    remove_stale_temps(args.out)
    written = combine_runs(args.runs, args.out)
    if not args.quiet:
        print(f"combined {len(written)} tables of {len(args.runs)} runs into {args.out} "
              f"(summary: {args.out / 'summary.md'})")
    return 0

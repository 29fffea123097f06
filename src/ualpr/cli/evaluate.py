"""`ualpr evaluate`: score descriptors or a trained method on benchmark sets.

    ualpr evaluate --database-pickle DB --query-pickle Q --descriptors D.npz --out DIR [--root R]
    ualpr evaluate --insession-pickle S --descriptors D.npz [--method stun] --out DIR
    ualpr evaluate --method NAME --runs RUN... --data DIR --out DIR

Outputs go to DIR (`DIR/<set>/` with `--data`): `metrics.json` (with 95% bootstrap intervals),
`queries.csv` (the per-query table every metric comes from) and `config.json`. This module only
parses arguments; the evaluation is `ualpr.methods.evaluate` and `ualpr.evaluation.pipeline`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ualpr.cli.options import (
    HelpFormatter,
    add_device_option,
    add_out_option,
    add_quiet_option,
    examples,
    positive,
    seed,
)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "evaluate",
        help="evaluate descriptors or a trained method on benchmark sets",
        description=__doc__.split("\n\n")[0],
        epilog=examples(*(line.strip() for line in __doc__.split("\n\n")[1].splitlines())),
        formatter_class=HelpFormatter,
    )
    sets = p.add_argument_group("benchmark set (cross-run: both pickles; in-session: one)")
    sets.add_argument("--database-pickle", type=Path, metavar="DB",
                      help="<name>_evaluation_database.pickle of a cross-run set")
    sets.add_argument("--query-pickle", type=Path, metavar="Q",
                      help="<name>_evaluation_query.pickle of the same set")
    sets.add_argument("--insession-pickle", type=Path, metavar="S",
                      help="in-session (MulRan-style) <name>_evaluation_database.pickle")
    sets.add_argument("--root", type=Path, metavar="R",
                      help="dataset root of the pickles' relative paths; when given, every "
                           "submap file is checked to exist (and .bin sizes)")
    sets.add_argument("--data", type=Path, metavar="DIR",
                      help="with --method --runs: evaluate every set of this benchmark folder")
    sets.add_argument("--sets", nargs="+", metavar="NAME", help="with --data: only these sets")
    src = p.add_argument_group("what to evaluate")
    src.add_argument("--descriptors", type=Path, metavar="D.npz",
                     help="npz with 'paths' (as in the pickles) and 'descriptors' (M, N, L) or "
                          "(N, L) float; optional 'variance' of the same shape (then name the "
                          "method whose uncertainty it is: --method stun or ppe)")
    src.add_argument("--method", default=None, metavar="NAME|YAML",
                     help="a method (standard, ppe, stun, dropout, ensemble, ... or a "
                          "configs/methods/*.yaml): with --runs, the trained method; with "
                          "--descriptors, its matcher scores the file (default: standard)")
    src.add_argument("--runs", nargs="+", type=Path, metavar="RUN_DIR",
                     help="the run folder(s) `ualpr train --method` wrote (ensemble: the "
                          "members, or their parent folder)")
    src.add_argument("--cache", type=Path, metavar="DIR",
                     help="descriptor cache (default: OUT/descriptor_cache)")
    add_device_option(src, what="the method's networks (with --runs)")
    proto = p.add_argument_group("protocol")
    proto.add_argument("--k", type=int, default=25, help="largest K of Recall@K")
    proto.add_argument("--exclude-seconds", type=float, default=90.0,
                       help="in-session: scans this recent are neither queries nor database "
                            "(the paper's 90 s)")
    proto.add_argument("--revisit-m", type=float, default=10.0,
                       help="in-session: revisit / correct-match radius in metres")
    proto.add_argument("--boundary", choices=("paper", "released"), default="paper",
                       help="in-session database: 'paper' (scans more than 90 s older) or "
                            "'released' (plus the released code's one boundary scan)")
    proto.add_argument("--positive-m", type=positive, default=None, metavar="M",
                       help="cross-run: recompute the positives within M metres (default: the "
                            "pickles' own, 25 m in the benchmarks)")
    ci = p.add_argument_group("confidence intervals (paired bootstrap over queries)")
    ci.add_argument("--bootstrap", type=int, default=1000, metavar="N",
                    help="bootstrap resamples for the 95%% intervals; 0: none")
    ci.add_argument("--bootstrap-seed", type=seed, default=0, metavar="S",
                    help="seed of the resamples")
    ci.add_argument("--block-seconds", type=float, default=30.0, metavar="S",
                    help="in-session: resample blocks of this many seconds of scans, since "
                         "neighbouring scans are correlated")
    add_out_option(p, "output folder")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the results an --out folder already holds")
    add_quiet_option(p, "progress bar over the embedding")
    p.set_defaults(func=handler)


RESULT_FILES = ("metrics.json", "*/metrics.json", "summary.json")


def refuse_results(out: Path) -> None:
    """An --out that holds an evaluation's results is not overwritten silently (another
    method's numbers replaced, or mixed with them in `--data`'s sets)."""
    from ualpr.errors import ConfigError

    held = next((p for pattern in RESULT_FILES for p in sorted(out.glob(pattern))), None)
    if held is not None:
        raise ConfigError(f"--out {out}: holds results ({held}); give a new folder, or "
                          "--overwrite to replace them")


def handler(args: argparse.Namespace) -> int:
    from ualpr.data.sets import load_evaluation_set
    from ualpr.devices import resolve_device
    from ualpr.errors import UalprError
    from ualpr.evaluation.bootstrap import BootstrapOptions
    from ualpr.evaluation.pipeline import summary_lines, write_evaluation
    from ualpr.evaluation.protocols import ProtocolOptions
    from ualpr.fileio import check_output_dir, remove_stale_temps
    from ualpr.methods.evaluate import (
        evaluate_descriptor_file,
        evaluate_method,
        evaluate_method_on_folder,
        load_method,
    )

    # options, the device and the output place first, before anything is loaded
    device = str(resolve_device(args.device))
    protocol = ProtocolOptions(args.k, args.exclude_seconds, args.revisit_m, args.boundary,
                               args.positive_m)
    bootstrap = BootstrapOptions(args.bootstrap, args.bootstrap_seed, args.block_seconds)
    check_output_dir(args.out)
    if args.cache is not None:
        check_output_dir(args.cache, "--cache")
    if not args.overwrite:
        refuse_results(args.out)
    remove_stale_temps(args.out)

    def show(evaluation) -> None:  # noqa: ANN001
        print("\n".join(summary_lines(evaluation)))

    arguments = {**{k: v for k, v in vars(args).items() if k != "func"}, "device": device}
    if args.descriptors is not None:
        if args.runs:
            raise UalprError("give either --descriptors (scored by --method's matcher) or "
                             "--method with --runs, not both")
        s = load_evaluation_set(args.database_pickle, args.query_pickle, args.insession_pickle,
                                args.root)
        evaluation = evaluate_descriptor_file(args.descriptors, s, args.method,
                                              protocol=protocol, bootstrap=bootstrap)
        write_evaluation(args.out, evaluation, {"command": "evaluate", **arguments})
        show(evaluation)
        return 0
    if args.method is None:
        raise UalprError("nothing to evaluate: give --descriptors D.npz or --method NAME --runs")
    if args.data is not None:
        evaluate_method_on_folder(args.method, args.runs or [], args.data, args.out,
                                  sets=args.sets, cache_dir=args.cache, device=device,
                                  protocol=protocol, bootstrap=bootstrap, show=show,
                                  progress=not args.quiet)
        return 0
    s = load_evaluation_set(args.database_pickle, args.query_pickle, args.insession_pickle,
                            args.root)
    method = load_method(args.method, args.runs or [], device)
    evaluation = evaluate_method(method, s, cache_dir=args.cache or args.out / "descriptor_cache",
                                 protocol=protocol, bootstrap=bootstrap, progress=not args.quiet)
    write_evaluation(args.out, evaluation, {"command": "evaluate", **arguments})
    show(evaluation)
    return 0

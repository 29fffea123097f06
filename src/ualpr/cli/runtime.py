"""`ualpr runtime`: queries per second and ms per query of every method (the paper's Table III).

Everything is timed on this machine and `--device` in one run, at batch 1, including retrieval
against a database of `--database-size` entries on that device; each row is the median over
`--queries` x `--rounds` queries with their interquartile range. The last line is JSON with
`ratio_<method>` relative to Standard (e.g. `ratio_ensemble5`, `ratio_dropout5`, `ratio_ppe`,
`ratio_stun`); `--out DIR` also writes the rows to `DIR/runtime.json`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING

from ualpr.cli.options import (
    HelpFormatter,
    add_device_option,
    add_out_option,
    add_quiet_option,
    count,
    examples,
)

RUNTIME_JSON = "runtime.json"

if TYPE_CHECKING:
    import torch


def _row(text: str) -> tuple[str, str, int]:
    """`NAME` or `NAME:SIZE` (members / passes), e.g. `ensemble:10`; the name must be a method."""
    from ualpr.errors import ConfigError
    from ualpr.methods import method_class

    name, _, size = text.partition(":")
    try:
        method_class(name)
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    n = count(size) if size else method_class(name).size(None, None)  # the method's default
    if n > 1000:
        raise argparse.ArgumentTypeError(f"{text!r}: at most 1000 members or passes")
    return (f"{name}{n}" if n > 1 else name, name, n)


def _model(text: str) -> str:
    from ualpr.models import MODELS

    if text not in MODELS:
        raise argparse.ArgumentTypeError(f"unknown model {text!r} (known: "
                                         f"{', '.join(sorted(MODELS))})")
    return text


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "runtime", help="time every uncertainty method per query",
        description="Queries per second and ms per query at batch 1 (embedding + retrieval) for "
                    "each method, on this machine, in one run.",
        formatter_class=HelpFormatter,
        epilog=examples(
            "ualpr runtime",
            "ualpr runtime --device cuda --methods standard ensemble:10 dropout:5 --out timing",
            "ualpr runtime --device cpu --threads 2 --queries 20 --rounds 3"),
    )
    p.add_argument("--methods", nargs="+", type=_row, metavar="NAME[:SIZE]",
                   help="rows to time (default: standard ppe stun dropout:5 ensemble:5)")
    p.add_argument("--model", type=_model, default="minkloc3d",
                   help="base network")
    p.add_argument("--database-size", type=count, default=1000,
                   help="entries of the synthetic database each query is matched against")
    p.add_argument("--queries", type=count, default=50,
                   help="queries per round and method")
    p.add_argument("--rounds", type=count, default=5,
                   help="interleaved rounds over the methods")
    p.add_argument("--points", type=count, default=4096, help="points per synthetic cloud")
    p.add_argument("--threads", type=count, default=None, help="torch intra-op threads")
    add_device_option(p, what="the networks, the database and the matching")
    add_out_option(p, f"also write the rows to DIR/{RUNTIME_JSON}", required=False)
    # the earlier spelling: --json FILE names the file itself
    p.add_argument("--json", default=None, metavar="FILE", help=argparse.SUPPRESS)
    add_quiet_option(p, "table: only the JSON line")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    import torch

    from ualpr.devices import resolve_device
    from ualpr.fileio import check_output_file, remove_stale_temps, write_text_atomic
    from ualpr.methods.runtime import (
        DEFAULT_ROWS,
        format_table,
        measure_runtime,
        ratios,
        synthetic_clouds,
        with_baseline,
    )

    device = resolve_device(args.device)  # a missing GPU is refused before any work
    target = _target(args)
    if target is not None:  # before the minutes of timing, not after them
        check_output_file(target, "--json" if args.json else "--out")
        remove_stale_temps(target.parent, recursive=False, of=target.name)
    if args.threads:
        torch.set_num_threads(args.threads)
    rows = with_baseline(args.methods or DEFAULT_ROWS)
    clouds = synthetic_clouds(max(args.queries, 8), args.points)
    result = measure_runtime(rows, model=args.model, clouds=clouds,
                             database_size=args.database_size, queries=args.queries,
                             rounds=args.rounds, device=device)
    if not args.quiet:
        print(f"batch 1, database {args.database_size}, {torch.get_num_threads()} threads, "
              f"{_device_name(device)}; median and interquartile range of "
              f"{args.queries} x {args.rounds} queries")
        print(format_table(result))
    summary = ratios(result)
    if target is not None:
        payload = {"device": str(device),
                   "rows": [{**r.__dict__, "queries_per_second": r.queries_per_second}
                            for r in result], **summary}
        write_text_atomic(target, json.dumps(payload, indent=2) + "\n")
    print(json.dumps(summary))
    return 0


def _target(args: argparse.Namespace) -> Path | None:
    """The JSON file to write: `--out DIR`'s runtime.json, or the file `--json` names."""
    from ualpr.errors import ConfigError

    if args.out is not None and args.json is not None:
        raise ConfigError("give --out DIR (or the older --json FILE), not both")
    if args.out is not None:
        from ualpr.fileio import check_output_dir

        return check_output_dir(args.out) / RUNTIME_JSON
    return None if args.json is None else Path(args.json)


def _device_name(device: torch.device) -> str:
    if device.type != "cuda":
        return str(device)
    import torch

    return f"{device} ({torch.cuda.get_device_name(device)})"

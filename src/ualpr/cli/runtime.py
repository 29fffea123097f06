"""`ualpr runtime`: queries per second and ms per query of every method (the paper's Table III).

Everything is timed on this machine in one run, at batch 1, including retrieval against a
database of `--database-size` entries; the last line is JSON with `ratio_<method>` relative to
Standard (e.g. `ratio_ensemble5`, `ratio_dropout5`, `ratio_ppe`, `ratio_stun`).
"""

from __future__ import annotations

import argparse
import json


def _row(text: str) -> tuple[str, str, int]:
    """`NAME` or `NAME:SIZE` (members / passes), e.g. `ensemble:10`."""
    name, _, size = text.partition(":")
    n = int(size) if size else (5 if name in ("dropout", "ensemble") else 1)
    return (f"{name}{n}" if n > 1 else name, name, n)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "runtime", help="time every uncertainty method per query",
        description="Queries per second and ms per query at batch 1 (embedding + retrieval) for "
                    "each method, on this machine, in one run.",
    )
    p.add_argument("--methods", nargs="+", type=_row, metavar="NAME[:SIZE]",
                   help="rows to time (default: standard ppe stun dropout:5 ensemble:5)")
    p.add_argument("--model", default="minkloc3d", help="base network (default: minkloc3d)")
    p.add_argument("--database-size", type=int, default=1000)
    p.add_argument("--queries", type=int, default=10, help="queries per round and method")
    p.add_argument("--rounds", type=int, default=3, help="interleaved rounds over the methods")
    p.add_argument("--points", type=int, default=4096, help="points per synthetic cloud")
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    p.add_argument("--device", default="cpu", help="cpu (the paper's numbers are GPU)")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the rows as JSON")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    import torch

    from ualpr.fileio import write_text_atomic
    from ualpr.methods.runtime import (
        DEFAULT_ROWS,
        format_table,
        measure_runtime,
        ratios,
        synthetic_clouds,
    )

    if args.threads:
        torch.set_num_threads(args.threads)
    rows = args.methods or list(DEFAULT_ROWS)
    if not any(label == "standard" for label, _, _ in rows):
        rows = [DEFAULT_ROWS[0], *rows]
    clouds = synthetic_clouds(max(args.queries, 8), args.points)
    result = measure_runtime(rows, model=args.model, clouds=clouds,
                             database_size=args.database_size, queries=args.queries,
                             rounds=args.rounds)
    print(f"batch 1, database {args.database_size}, {torch.get_num_threads()} threads, "
          f"{args.device}")
    print(format_table(result))
    summary = ratios(result)
    if args.json:
        payload = {"rows": [{**r.__dict__, "queries_per_second": r.queries_per_second}
                            for r in result], **summary}
        write_text_atomic(args.json, json.dumps(payload, indent=2) + "\n")
    print(json.dumps(summary))
    return 0

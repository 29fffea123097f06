"""Throughput of `ualpr generate` with the default sensor (64 beams x 1024 columns).

Generates single-scan submaps of all four styles into a temporary folder and prints the rate;
peak RSS is the largest of this process and its workers. The last line is JSON with
`submaps_per_s` and `peak_rss_gb`. Timings on shared machines are noisy: run it twice.

    .venv/bin/python benchmarks/bench_generate.py [--workers 2] [--size 800] [--runs 2]
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import time

from ualpr.data.synthetic.config import parse_config
from ualpr.data.synthetic.generate import generate


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--size", type=float, default=800.0, help="world side in metres")
    p.add_argument("--runs", type=int, default=2)
    p.add_argument("--route", type=float, default=400.0, help="route length in metres")
    args = p.parse_args(argv)
    envs = [
        {"name": style, "style": style,
         "size_m": [args.size * (2.5 if style == "riverside" else 1.0),
                    args.size * (0.5 if style == "riverside" else 1.0)],
         "cross_run": {"runs": args.runs, "reverse_runs": 1, "route_m": args.route,
                       "test_regions": 1, "test_region_m": 120, "train_spacing_m": 10,
                       "test_spacing_m": 10}}
        for style in ("oldtown", "suburb", "campus", "riverside")
    ]
    config = parse_config({"seed": 1, "environments": envs}, "bench")
    with tempfile.TemporaryDirectory() as out:
        start = time.perf_counter()
        summary = generate(config, out, workers=args.workers, progress=False)
        elapsed = time.perf_counter() - start
    n = sum(r["count"] for e in summary["environments"] for r in e["runs"])
    rss_kb = max(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
                 resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)
    print(f"{n} submaps in {elapsed:.1f} s with {args.workers} workers "
          f"(world {args.size:.0f} m, sets and pickles included)", file=sys.stderr)
    print(json.dumps({"submaps_per_s": round(n / elapsed, 2), "peak_rss_gb":
                      round(rss_kb / 1024**2, 3), "submaps": n, "workers": args.workers,
                      "seconds": round(elapsed, 2)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Run time of every uncertainty method per query (the paper's Table III), on this machine.

    .venv/bin/python benchmarks/bench_methods.py [--queries 10 --rounds 3 --threads 2 ...]

The same as `ualpr runtime` (same options); the last line is JSON with `ratio_ensemble5`,
`ratio_dropout5`, `ratio_ppe`, `ratio_stun` (ms per query relative to Standard). Targets on a
2-core CPU: ensemble / dropout x5 <= 3.5, PPE / STUN <= 1.2 (members and passes share the
quantisation and kernel maps; dropout passes also share everything before the dropout layer).
"""

from __future__ import annotations

import sys

from ualpr.cli import main

if __name__ == "__main__":
    sys.exit(main(["runtime", *sys.argv[1:]]))

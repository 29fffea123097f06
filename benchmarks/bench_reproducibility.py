"""How often a fresh process computes its first large `log` at low accuracy, with and without
the vector-math warm-up of `ualpr.reproducibility` (pytorch/pytorch#188792).

Each trial is a fresh process: a few matrix products (the thread pool at work, as in a network's
first layers), then `log_` of 285,504 floats on the intra-op threads, compared with a float64
log. The correct result is within 5e-7; a chunk computed by MKL's low-accuracy kernel is off by
up to 4e-5, and a trial counts as bad above 1e-5. Trials run three at a time so that the cores
are contended, which the race needs. Variants alternate by wave: `warm-up` calls
`prepare_cpu_math()` first (what every ualpr trainer and embedding does), `baseline` does not.
In the smoke benchmark this race made about one fresh training process in ten train another
network. The last line is JSON.

    python benchmarks/bench_reproducibility.py [--waves 15] [--parallel 3]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

TRIAL = """
import sys, torch
if sys.argv[1] == "warm-up":
    from ualpr.reproducibility import prepare_cpu_math
    prepare_cpu_math()
g = torch.Generator().manual_seed(0)
a = torch.randn(4000, 64, generator=g)
for _ in range(3):
    (a.t() @ a).relu_()
x = torch.rand(285504, generator=g) * 3 + 1e-3
err = (x.clone().log_().double() - x.double().log()).abs().max().item()
print(err)
"""


def wave(variant: str, parallel: int) -> list[float]:
    procs = [subprocess.Popen([sys.executable, "-c", TRIAL, variant], stdout=subprocess.PIPE,
                              text=True) for _ in range(parallel)]
    return [float(p.communicate()[0]) for p in procs]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--waves", type=int, default=15, help="waves per variant")
    parser.add_argument("--parallel", type=int, default=3, help="processes per wave")
    args = parser.parse_args()
    errors: dict[str, list[float]] = {"warm-up": [], "baseline": []}
    for i in range(args.waves):
        for variant in errors:
            errors[variant] += wave(variant, args.parallel)
        bad = {v: sum(e > 1e-5 for e in errs) for v, errs in errors.items()}
        print(f"wave {i + 1}/{args.waves}: low-accuracy first logs so far {bad}", flush=True)
    for variant, errs in errors.items():
        print(f"{variant:8s}: {sum(e > 1e-5 for e in errs)} of {len(errs)} fresh processes "
              f"computed their first log at low accuracy (worst error {max(errs):.1e})")
    print(json.dumps({"processes": len(errors["warm-up"]),
                      "bad_warm_up": sum(e > 1e-5 for e in errors["warm-up"]),
                      "bad_baseline": sum(e > 1e-5 for e in errors["baseline"]),
                      "worst_error_warm_up": max(errors["warm-up"]),
                      "worst_error_baseline": max(errors["baseline"])}))


if __name__ == "__main__":
    main()

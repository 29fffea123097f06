"""The main job, as the README's first command runs it: the demo benchmark measures something,
and reproduces the committed results (`docs/results/demo.json`).

Slow (about 20 minutes on 2 cores): CI runs it through `make test-slow`.
"""

import csv
import math
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ualpr.benchmark.results import comparable, differences, read_results

REPO = Path(__file__).resolve().parents[2]
COMMITTED = REPO / "docs" / "results" / "demo.json"
# Training is deterministic for a thread count (docs/training.md), so a fresh run must give the
# committed numbers; the tolerance only absorbs the last digits of a float's JSON form.
TOLERANCE = 1e-6


@pytest.mark.slow
def test_demo_benchmark_is_meaningful_and_reproduces_the_committed_results(tmp_path):
    out = tmp_path / "demo"
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "ualpr", "benchmark", "--config",
                    str(REPO / "configs" / "benchmark" / "demo.yaml"), "--out", str(out), "-q"],
                   check=True, timeout=3600)
    print(f"demo benchmark: {time.perf_counter() - start:.0f} s")
    with open(out / "tables" / "table1_native.csv") as f:
        rows = {r["method"]: r for r in csv.DictReader(f)}
    for row in rows.values():
        values = [v for k, v in row.items() if k not in ("trained on", "method")
                  and not k.endswith(("_lo", "_hi"))]
        assert all(math.isfinite(float(v)) for v in values if v != ""), row["method"]
    standard = rows["standard"]
    assert float(standard["oldtown R@1"]) >= 80.0  # the bar for a meaningful demo
    assert float(standard["oldtown AuROC"]) >= 70.0  # uncertainty well above chance
    fresh, committed = read_results(out / "results.json"), read_results(COMMITTED)
    changed = differences(comparable(committed), comparable(fresh), TOLERANCE)
    assert not changed, ("the demo's results differ from docs/results/demo.json (update it "
                         "deliberately, with the reason in the commit):\n"
                         + "\n".join(changed[:40]))

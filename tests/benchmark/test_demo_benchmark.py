"""The main job, as the README's first command runs it: the demo benchmark measures something.

Slow (about 15 minutes on 2 cores): CI runs it through `make test-slow`.
"""

import csv
import math
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_demo_benchmark_standard_is_meaningful_on_its_training_environment(tmp_path):
    out = tmp_path / "demo"
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "ualpr", "benchmark", "--config",
                    str(REPO / "configs" / "benchmark" / "demo.yaml"), "--out", str(out), "-q"],
                   check=True, timeout=3600)
    print(f"demo benchmark: {time.perf_counter() - start:.0f} s")
    with open(out / "tables" / "table1_native.csv") as f:
        rows = {r["method"]: r for r in csv.DictReader(f)}
    assert set(rows) == {"standard", "ppe", "stun", "dropout", "ensemble", "distilled", "packed",
                         "standard+spread", "standard+margin", "standard+ratio",
                         "standard+zscore"}
    for row in rows.values():
        assert all(math.isfinite(float(v)) for k, v in row.items() if k not in
                   ("trained on", "method"))
    standard = rows["standard"]
    assert float(standard["oldtown R@1"]) >= 80.0  # the bar for a meaningful demo
    assert float(standard["oldtown AuROC"]) >= 70.0  # uncertainty well above chance

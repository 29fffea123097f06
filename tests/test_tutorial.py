"""docs/tutorial.md works as written: its shell blocks run in order, in one shell, in an empty
folder, after the files it asks the reader to save (code blocks starting `# save as NAME`) are
written there; `ualpr` and `python` are this checkout's (`sys.executable -m ualpr`). Then the
outputs the tutorial names must exist and say what it says they do.

Slow (a few minutes on 2 cores: the smoke worlds, one small network trained once).
"""

from __future__ import annotations

import csv
import json
import os
import re
import shlex
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
TUTORIAL = REPO / "docs" / "tutorial.md"
FENCE = re.compile(r"^```(\w*)[^\n]*\n(.*?)^```[ \t]*$", re.M | re.S)
SAVE_AS = re.compile(r"\A#\s*save as (\S+)\s*\n")
MARK = "@@tutorial block"

# What the tutorial tells the reader to look at, by walk-through.
OUTPUTS = (
    "handcrafted.py", "height.npz", "grid.npz", "eval/height/metrics.json",
    "eval/grid/metrics.json", "eval/grid/queries.csv", "eval/grid_loop/metrics.json",
    "my_method/consensus.py", "bench/report.md", "bench/report.html",
    "bench/tables/table1_native.md", "bench/tables/differences.md", "bench/results.json",
    "bench/runs/smoke_town/standard/recipe.json",
    "lc/closures.csv", "lc/route.png", "lc/summary.json", "lc/evaluation/queries.csv",
    "maps/day1/bundle.json", "loc_day2/evaluation/queries.csv", "cal/threshold.json",
    "loc_day3/closures.csv", "loc_day3/route.png", "maps/day1_calibrated/bundle.json",
)


def tutorial_blocks(text: str) -> tuple[list[str], dict[str, str]]:
    """The shell blocks in order, and the files to save (name -> content)."""
    shell: list[str] = []
    files: dict[str, str] = {}
    for lang, body in FENCE.findall(text):
        saved = SAVE_AS.match(body)
        if saved:
            assert saved.group(1) not in files, f"{saved.group(1)} is saved twice"
            files[saved.group(1)] = body
        elif lang in ("bash", "sh", "shell"):
            shell.append(body)
    return shell, files


def _script(blocks: list[str]) -> str:
    lines = ["set -euo pipefail",
             'ualpr() { "$TUTORIAL_PYTHON" -m ualpr "$@"; }',
             'python() { "$TUTORIAL_PYTHON" "$@"; }']
    for i, body in enumerate(blocks, 1):
        first = body.strip().splitlines()[0]
        lines.append(f"echo \"{MARK} {i} at $SECONDS s:\" {shlex.quote(first)}")
        lines.append(body)
    return "\n".join(lines) + "\n"


def test_the_tutorial_runs_as_written(tmp_path) -> None:
    text = TUTORIAL.read_text(encoding="utf-8")
    blocks, files = tutorial_blocks(text)
    assert len(blocks) >= 10 and {"handcrafted.py", "my_bench.yaml", "use_map.py"} <= set(files)
    for name in OUTPUTS:  # the list here is what the page names (a file or its folder)
        named = name if "/" not in name else name.rsplit("/", 1)[0]
        assert named in text, f"docs/tutorial.md no longer mentions {named}"

    work = tmp_path / "tutorial"
    for name, body in files.items():
        (work / name).parent.mkdir(parents=True, exist_ok=True)
        (work / name).write_text(body, encoding="utf-8")
    env = {**os.environ, "TUTORIAL_PYTHON": sys.executable, "PYTHONUNBUFFERED": "1",
           "PYTHONPATH": os.pathsep.join([str(REPO / "src"),
                                          *filter(None, [os.environ.get("PYTHONPATH")])])}
    start = time.perf_counter()
    done = subprocess.run(["bash", "-c", _script(blocks)], cwd=work, env=env, text=True,
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, timeout=1200)
    seconds = time.perf_counter() - start
    log = done.stdout
    print(log[-6000:])
    print(f"tutorial: {len(blocks)} shell blocks in {seconds:.0f} s")
    if done.returncode != 0:
        at = [line for line in log.splitlines() if line.startswith(MARK)]
        pytest.fail(f"exit code {done.returncode} in {at[-1] if at else 'the set-up'}:\n"
                    + log[-4000:])

    for name in OUTPUTS:
        assert (work / name).is_file(), name

    # 1. the occupancy grid recognises places better than the height histogram
    recall = {d: json.loads((work / "eval" / d / "metrics.json").read_text())["recall@1"]
              for d in ("height", "grid")}
    assert recall["grid"] > recall["height"], recall
    loop = json.loads((work / "eval" / "grid_loop" / "metrics.json").read_text())
    assert loop["protocol"] == "insession" and loop["num_no_match"] > 0

    # 2. the method of one's own is in the tables, ranks like Standard, scores by its own U
    with open(work / "bench" / "tables" / "table1_native.csv") as f:
        rows = {r["method"]: r for r in csv.DictReader(f)}
    assert set(rows) == {"standard", "standard+margin", "standard+consensus"}
    assert rows["standard+consensus"]["smoke_town R@1"] == rows["standard"]["smoke_town R@1"]
    with open(work / "bench" / "results" / "smoke_town" / "standard+consensus" / "smoke_town" /
              "queries.csv") as f:
        table = list(csv.DictReader(f))
    assert any(r["uncertainty"] != r["uncertainty_similarity"] for r in table)
    config = (work / "bench" / "benchmark_config.yaml").read_text()
    assert "k: 5" in config  # the --set of the second run reached the saved config

    # 3. loop closure saw revisits; a threshold was found on day 2 and applied to day 3, by the
    # command and through the API, whose bundle keeps it
    closures = json.loads((work / "lc" / "summary.json").read_text())["closures"]
    assert closures["scans_with_true_match"] > 10
    threshold = json.loads((work / "cal" / "threshold.json").read_text())
    assert threshold["threshold"] is not None
    summary = json.loads((work / "loc_day3" / "summary.json").read_text())
    assert summary["calibrated"] and summary["closures"]["accepted"] > 0
    bundle = json.loads((work / "maps" / "day1_calibrated" / "bundle.json").read_text())
    assert bundle["threshold"] == threshold["threshold"]
    assert len(re.findall(r"m away, U .*(accepted|rejected), P\(correct\)", log)) >= 3

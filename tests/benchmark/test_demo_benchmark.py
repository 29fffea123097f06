"""The main job, as the README's first command runs it: the demo benchmark measures something,
reproduces the committed results (`docs/results/demo.json`), and its trained network closes
loops on a raw KITTI-layout recording (docs/localization.md).

Slow (about 20 minutes on 2 cores, one demo run shared by the tests here): CI runs it through
`make test-slow`.
"""

import csv
import json
import math
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ualpr.benchmark.results import comparable, differences, read_results

REPO = Path(__file__).resolve().parents[2]
COMMITTED = REPO / "docs" / "results" / "demo.json"
# Training is deterministic for a thread count on one kind of CPU (docs/training.md), so a fresh
# run there must give the committed numbers; the tolerance only absorbs the last digits of a
# float's JSON form. On another kind of CPU (the committed file names the one it came from) MKL
# and oneDNN take other kernels whose sums round differently, and training follows another
# trajectory, like another seed: measured between an Intel Xeon and an AMD EPYC, the averages
# over sets moved by up to 3.5 points (R@1, AuROC, AuER) and single cells by up to 7.7. There the
# data must be identical and the averages within CROSS_MACHINE_POINTS.
TOLERANCE = 1e-6
CROSS_MACHINE_POINTS = 6.0
HEADLINE = ("recall@1", "auroc", "auer")


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("demo") / "demo"
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "ualpr", "benchmark", "--config",
                    str(REPO / "configs" / "benchmark" / "demo.yaml"), "--out", str(out), "-q"],
                   check=True, timeout=3600)
    print(f"demo benchmark: {time.perf_counter() - start:.0f} s")
    return out


@pytest.mark.slow
def test_demo_benchmark_is_meaningful_and_reproduces_the_committed_results(demo):
    out = demo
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
    if fresh["machine"] == committed["machine"]:
        changed = differences(comparable(committed), comparable(fresh), TOLERANCE)
        assert not changed, ("the demo's results differ from docs/results/demo.json (update it "
                             "deliberately, with the reason in the commit):\n"
                             + "\n".join(changed[:40]))
        return
    print(f"demo results from {committed['machine']!r}, this is {fresh['machine']!r}: "
          f"comparing the data exactly and the averages within {CROSS_MACHINE_POINTS} points")
    same = {k: committed[k] == fresh[k] for k in ("format", "benchmark", "seed", "baseline",
                                                  "bootstrap", "sets")}
    assert all(same.values()), same
    for train, methods in committed["cells"].items():
        assert sorted(methods) == sorted(fresh["cells"][train])
        for method, sets in methods.items():
            for name, cell in sets.items():
                new = fresh["cells"][train][method][name]
                assert (cell["num_queries"], cell["num_no_match"]) == \
                    (new["num_queries"], new["num_no_match"]), (method, name)
    moved = [(train, method, group, key, round(values[key] - new_values[key], 2))
             for train, methods in committed["averages"].items()
             for method, groups in methods.items() for group, values in groups.items()
             for key in HEADLINE
             for new_values in [fresh["averages"][train][method][group]]
             if abs(values[key] - new_values[key]) > CROSS_MACHINE_POINTS]
    assert not moved, f"averages moved by more than {CROSS_MACHINE_POINTS} points: {moved}"


@pytest.mark.slow
def test_the_demo_network_closes_loops_on_a_raw_kitti_recording(demo, tmp_path):
    """The walk-through of docs/localization.md: the demo's Standard run, a raw recording in
    the KITTI layout, `ualpr loop-closure`, then a map bundle moved and `ualpr localize`."""
    from ualpr.cli import main
    from ualpr.data.synthetic.recordings import DriveConfig, write_recording

    run = demo / "runs" / "oldtown" / "standard"
    recipe = json.loads((run / "recipe.json").read_text())
    assert recipe["known"] and recipe["frame"] == "map-aligned"  # the cross-run submaps
    seq = write_recording(tmp_path / "kitti", "kitti", DriveConfig(laps=1.6)) / "sequences/00"
    out = tmp_path / "closures"
    assert main(["loop-closure", "--method", "standard", "--runs", str(run), "--input",
                 str(seq), "--format", "kitti", "--out", str(out), "-q"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["exclude_s"] == 30.0 and summary["closures"]["scans_with_true_match"] > 10
    for name in ("closures.csv", "route.png", "evaluation/queries.csv", "evaluation/metrics.json"):
        assert (out / name).is_file(), name
    assert main(["map", "build", "--method", "standard", "--runs", str(run), "--input",
                 str(seq), "--format", "kitti", "--out", str(tmp_path / "a" / "map"), "-q"]) == 0
    shutil.move(tmp_path / "a" / "map", tmp_path / "moved")
    again = write_recording(tmp_path / "kitti2", "kitti", DriveConfig(laps=1.0), seed=1)
    assert main(["localize", "--map", str(tmp_path / "moved"), "--input",
                 str(again / "sequences" / "00"), "--format", "kitti", "--out",
                 str(tmp_path / "loc"), "-q"]) == 0
    quality = json.loads((tmp_path / "loc" / "summary.json").read_text())["closures"]
    assert quality["top1_correct"] >= 0.5 * quality["scans"]  # the same road, driven again


REAL = REPO.parent / "shared" / "real" / "hku_pair"


@pytest.mark.slow
def test_the_demo_network_on_real_recordings(demo, tmp_path):
    """Real lidar (a Livox Avia, two handheld recordings of one place; development data that
    is not in the repository): loop closure on the first, the second against a map of the
    first through the transform between their worlds. The numbers go to docs, not asserts:
    a network trained on generated worlds is not expected to do well here (issue 20)."""
    if not (REAL / "HKU_1" / "poses.txt").is_file():
        pytest.skip(f"real recordings not found at {REAL}")
    from ualpr.cli import main

    run = demo / "runs" / "oldtown" / "standard"
    assert main(["loop-closure", "--method", "standard", "--runs", str(run), "--input",
                 str(REAL / "HKU_1"), "--format", "kitti", "--out", str(tmp_path / "lc"),
                 "-q"]) == 0
    assert main(["map", "build", "--method", "standard", "--runs", str(run), "--input",
                 str(REAL / "HKU_1"), "--format", "kitti", "--out", str(tmp_path / "map"),
                 "-q"]) == 0
    assert main(["localize", "--map", str(tmp_path / "map"), "--input", str(REAL / "HKU_2"),
                 "--format", "kitti", "--transform", str(REAL / "T_HKU1world_from_HKU2world.txt"),
                 "--positive-m", "5", "--out", str(tmp_path / "loc"), "-q"]) == 0  # 15 x 15 m
    for mode in ("lc", "loc"):
        summary = json.loads((tmp_path / mode / "summary.json").read_text())
        print(mode, json.dumps({"closures": summary["closures"], "metrics": summary["metrics"]}))
        assert summary["closures"]["scans_with_true_match"] > 50

"""The smoke benchmark end to end, and a run killed part-way that resumes to the same tables."""

import csv
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
CONFIG = REPO / "configs" / "benchmark" / "smoke.yaml"
METHODS = ("standard", "ppe", "stun", "dropout", "ensemble", "distilled", "standard+spread",
           "standard+margin", "standard+ratio", "standard+zscore", "standard+learned",
           "scancontext", "standard+verify", "scancontext+verify")
TEST_SETS = ("smoke_town", "smoke_river", "smoke_town_01")
# Everything but the run-time table, whose figures are measurements.
DETERMINISTIC_TABLES = ("table1_native.csv", "table1_similarity.csv", "table2_error_types.csv",
                        "ensemble_sizes.csv", "architectures.csv")

pytestmark = pytest.mark.slow


def _command(out: Path) -> list[str]:
    return [sys.executable, "-m", "ualpr", "benchmark", "--config", str(CONFIG), "--out",
            str(out), "-q"]


def _env() -> dict:
    return {**os.environ, "PYTHONUNBUFFERED": "1"}


def _rows(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("bench") / "full"
    subprocess.run(_command(out), check=True, env=_env(), timeout=1800)
    return out


def test_every_interval_in_results_json_has_its_value(finished):
    """A cell or an average that carries a metric's interval carries the metric itself."""
    from ualpr.evaluation.bootstrap import INTERVAL_METRICS

    results = json.loads((finished / "results.json").read_text())
    entries = [cell for methods in results["cells"].values() for sets in methods.values()
               for cell in sets.values()]
    entries += [avg for methods in results["averages"].values() for groups in methods.values()
                for avg in groups.values()]
    keys = [k + s for k in INTERVAL_METRICS for s in ("", "_similarity")]
    missing = {k for e in entries for k in keys if f"{k}_ci" in e and k not in e}
    assert not missing, missing
    verified = results["cells"]["smoke_town"]["standard+verify"]["smoke_town_01"]
    assert 0.0 <= verified["recall@100%precision"] <= 100.0


def test_report_tables_and_figures_hold_finite_numbers(finished):
    assert (finished / "report.md").is_file() and (finished / "report.html").is_file()
    rows = _rows(finished / "tables" / "table1_native.csv")
    assert [r["method"] for r in rows] == list(METHODS)
    for row in rows:
        for ts in TEST_SETS:
            for metric in ("R@1", "AuROC", "AuER"):
                assert math.isfinite(float(row[f"{ts} {metric}"])), (row["method"], ts, metric)
    runtime = _rows(finished / "tables" / "table3_runtime.csv")
    assert len(runtime) == len(METHODS)
    assert all(float(r["ms/query"]) > 0 for r in runtime)
    for fig in ("recall", "pr", "er", "ablation"):
        assert (finished / "figures" / f"{fig}_smoke_town.png").stat().st_size > 1000
    assert (finished / "figures" / "map_smoke_town_smoke_town_01.png").is_file()
    # the paper's Figure 4: Standard vs Ensembles for every network
    networks = {r["network"] for r in _rows(finished / "tables" / "architectures.csv")}
    assert networks == {"minkloc3d", "pointnetvlad", "transloc3d"}
    assert (finished / "figures" / "architectures_smoke_town.png").stat().st_size > 1000
    html = (finished / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 6
    assert html.index("id='summary'") < html.index("<nav>") < html.index("Table I:")
    assert (finished / "figures" / "forest_smoke_town.png").stat().st_size > 1000
    tidy = (finished / "tables" / "tidy.csv").read_text()
    assert "nan" not in tidy.lower() and len(tidy.splitlines()) > 100


def test_the_html_report_renders_in_a_real_browser(finished, tmp_path):
    """Every figure decodes and no table is wider than the page without its scroll wrapper."""
    from browser_probe import SCREEN, probe

    seen = probe(finished / "report.html", tmp_path)
    assert seen["images"] >= 6 and seen["broken"] == []
    assert seen["tables"] >= 5 and seen["overflowing"] == []
    # the verdict on the first screen: the summary's table whole, averages with intervals
    box = seen["summary"]
    assert box is not None and box["bottom"] <= SCREEN[1] and box["right"] <= SCREEN[0], box
    assert "all sets" in box["text"] and box["text"].count("[") >= len(METHODS)


def test_the_latex_tables_compile_in_an_ieee_paper(finished, tmp_path):
    from latex_probe import compile_tables

    assert compile_tables(sorted((finished / "tables").glob("*.tex")), tmp_path) == []


def test_killed_run_resumes_to_the_same_tables(finished, tmp_path):
    out = tmp_path / "killed"
    proc = subprocess.Popen(_command(out), env=_env(), stdout=subprocess.PIPE, text=True,
                            start_new_session=True)
    seen = []
    for line in proc.stdout:  # kill while the STUN student trains
        seen.append(line)
        if "[run]  train/smoke_town/stun" in line:
            time.sleep(3)
            os.killpg(proc.pid, signal.SIGKILL)
            break
    proc.wait(timeout=60)
    assert proc.returncode != 0, "the run finished before it could be killed"
    assert not (out / "report.md").exists()

    resumed = subprocess.run(_command(out), env=_env(), capture_output=True, text=True,
                             timeout=1800, check=True)
    assert "[skip] train/smoke_town/standard" in resumed.stdout
    assert "[skip] generate" in resumed.stdout
    # every step says which of how many it is, and the plan counted them all
    positions = [tuple(map(int, m)) for m in re.findall(r"\(step (\d+) of (\d+),",
                                                        resumed.stdout)]
    total = positions[0][1]
    assert [k for k, _ in positions] == list(range(1, total + 1))
    assert {n for _, n in positions} == {total}
    assert "about" in resumed.stdout  # an estimate of the time left once a step has run
    log = (out / "benchmark.log").read_text()
    assert "[run]  train/smoke_town/stun" in log and "report:" in log
    assert "Standard + learned" in resumed.stdout.split("trained on smoke_town")[-1]  # headline
    for name in DETERMINISTIC_TABLES:
        assert (out / "tables" / name).read_text() == (finished / "tables" / name).read_text()


def test_a_second_seed_combines_with_the_first(finished, tmp_path):
    out = tmp_path / "seed1"
    subprocess.run([*_command(out), "--seed", "1"], check=True, env=_env(), timeout=1800,
                   capture_output=True)
    seed0 = _rows(finished / "tables" / "table1_native.csv")
    seed1 = _rows(out / "tables" / "table1_native.csv")
    assert [r["method"] for r in seed1] == [r["method"] for r in seed0]
    assert seed1 != seed0  # another seed trains other networks
    combined = tmp_path / "combined"
    subprocess.run([sys.executable, "-m", "ualpr", "combine", str(finished), str(out), "--out",
                    str(combined)], check=True, env=_env(), timeout=300)
    rows = _rows(combined / "table1_native.csv")
    for r0, r1, r in zip(seed0, seed1, rows, strict=True):
        a, b = float(r0["smoke_river AuROC"]), float(r1["smoke_river AuROC"])
        assert float(r["smoke_river AuROC"]) == pytest.approx((a + b) / 2, abs=1e-3)
        assert float(r["smoke_river AuROC_std"]) == pytest.approx(abs(a - b) / math.sqrt(2),
                                                                  abs=1e-3)
    assert "± " in (combined / "summary.md").read_text()


REAL = REPO.parent / "shared" / "real" / "hku_pair"


@pytest.mark.skipif(not REAL.is_dir(), reason=f"the real development recordings are not at {REAL}")
def test_real_recordings_as_test_sets_beside_generated_ones(finished, tmp_path):
    """Real lidar recordings (`ualpr prepare kitti`, in-session with their own 30 s window)
    join the smoke benchmark's test sets in one report; the trained networks are reused.
    Runs last in this module: it adds sets to the shared run."""
    real = tmp_path / "real"
    prepare = [sys.executable, "-m", "ualpr", "prepare", "--format", "kitti", "--out", str(real),
               "--spacing-m", "0", "-q"]
    for name in ("HKU_1", "HKU_2"):
        subprocess.run(prepare + ["--input", str(REAL / name), "--name", name,
                                  "--exclude-seconds", "30"], check=True, env=_env(), timeout=600)
    subprocess.run(prepare + ["--input", str(REAL / "HKU_1"), str(REAL / "HKU_2"), "--transform",
                              "-", str(REAL / "T_HKU1world_from_HKU2world.txt"), "--protocol",
                              "cross-run", "--positive-m", "5", "--name", "HKU_cross"],
                   check=True, env=_env(), timeout=600)
    sets = "[" + ", ".join(TEST_SETS) + ", HKU_1, HKU_2, HKU_cross]"
    protocols = "{HKU_1: {exclude_seconds: 30}, HKU_2: {exclude_seconds: 30}}"
    done = subprocess.run(_command(finished) + [  # another config: --overwrite reuses the run
        "--overwrite", "--extra-data", str(real), "--set", f"test_on={sets}",
        "--set", f"protocols={protocols}"], env=_env(), timeout=1800,
        capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "train/" not in " ".join(re.findall(r"\[run\]\s+(\S+)", done.stdout))  # reused
    rows = _rows(finished / "tables" / "table1_native.csv")
    assert [r["method"] for r in rows] == list(METHODS)
    for row in rows:
        for name in ("HKU_1", "HKU_2", "HKU_cross"):
            assert math.isfinite(float(row[f"{name} R@1"])), (row["method"], name)
    config = json.loads((finished / "results" / "smoke_town" / "standard" / "HKU_1"
                         / "config.json").read_text())
    assert config["arguments"]["exclude_seconds"] == 30.0
    results = json.loads((finished / "results.json").read_text())
    cell = results["cells"]["smoke_town"]["scancontext"]["HKU_1"]
    assert cell["novel"] and cell["num_queries"] > 150
    assert cell["num_same_direction"] + cell["num_reverse"] > 150  # revisits with headings
    directions = _rows(finished / "tables" / "directions.csv")
    assert [r["method"] for r in directions] == list(METHODS)
    assert math.isfinite(float(directions[0]["HKU_1 same R@1"]))

"""`ualpr map build`, `ualpr loop-closure`, `ualpr localize` on generated raw KITTI recordings:
the files they write, their agreement with the benchmark's protocol, and one-line refusals."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from ualpr.cli import main
from ualpr.data.sets import insession_database_sizes
from ualpr.evaluation.table import QueryTable


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def closures(tmp_path_factory, loc_run, loop_recording) -> Path:
    out = tmp_path_factory.mktemp("lc") / "out"
    assert main(["loop-closure", "--method", "standard", "--runs", str(loc_run), "--input",
                 str(loop_recording), "--format", "kitti", "--out", str(out), "--k", "3",
                 "--exclude-seconds", "20", "--device", "cpu", "-q"]) == 0
    return out


def test_loop_closure_writes_closures_route_summary_and_protocol_metrics(closures) -> None:
    rows = _rows(closures / "closures.csv")
    assert list(rows[0]) == ["scan", "time_s", "match_1", "match_2", "match_3",
                             "similarity_1", "similarity_2", "similarity_3", "uncertainty",
                             "accepted", "p_correct", "status"]
    assert {r["status"] for r in rows} == {"ok"}
    times = np.array([float(r["time_s"]) for r in rows])
    sizes = insession_database_sizes(times, 20.0)
    for r, n in zip(rows, sizes):
        matches = [r[f"match_{j}"] for j in (1, 2, 3) if r[f"match_{j}"]]
        assert len(matches) == min(3, n)  # only scans older than the window are candidates
        assert all(int(m) < n for m in matches)  # scan names are their indices here
        sims = [float(r[f"similarity_{j}"]) for j in (1, 2, 3) if r[f"similarity_{j}"]]
        assert sims == sorted(sims, reverse=True)
        assert r["accepted"] == "0" and r["p_correct"] == ""  # uncalibrated: nothing accepted
        if n:
            assert float(r["uncertainty"]) == pytest.approx(-sims[0], abs=1e-5)
    # the protocol's top-1 of every query is the closure's match_1
    table = QueryTable.from_csv(closures / "evaluation" / "queries.csv")
    by_scan = {r["scan"]: r["match_1"] for r in rows}
    assert len(table) == int((sizes > 0).sum())
    for path, top1 in zip(table.query_path, table.top1_path):
        assert by_scan[path] == top1
    summary = json.loads((closures / "summary.json").read_text())
    metrics = json.loads((closures / "evaluation" / "metrics.json").read_text())
    assert summary["metrics"]["recall@1"] == pytest.approx(metrics["recall@1"])
    assert summary["closures"]["top1_correct"] == int(table.correct.sum())
    assert summary["recipe"]["frame"] == "sensor" and summary["exclude_s"] == 20.0
    assert (closures / "route.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_calibrated_loop_closure_accepts_and_reports_precision(closures, tmp_path, loc_run,
                                                               loop_recording) -> None:
    table = closures / "evaluation" / "queries.csv"
    assert main(["calibrate", str(table), "--target", "0.5", "--delta", "0.5",
                 "--out", str(tmp_path / "cal")]) in (0, 2)
    record = {"threshold": -0.9, "score": "native", "method": "standard",
              "p_correct": {"knots": [-1.0, 0.0], "values": [0.9, 0.1]}}
    (tmp_path / "threshold.json").write_text(json.dumps(record))
    out = tmp_path / "out"
    assert main(["loop-closure", "--method", "standard", "--runs", str(loc_run), "--input",
                 str(loop_recording), "--format", "kitti", "--out", str(out),
                 "--exclude-seconds", "20", "--threshold", str(tmp_path / "threshold.json"),
                 "-q"]) == 0
    rows = [r for r in _rows(out / "closures.csv") if r["uncertainty"]]
    for r in rows:
        u = float(r["uncertainty"])
        assert r["accepted"] == ("1" if u <= -0.9 else "0")
        assert float(r["p_correct"]) == pytest.approx(np.interp(u, [-1, 0], [0.9, 0.1]),
                                                      abs=1e-4)
    q = json.loads((out / "summary.json").read_text())["closures"]
    assert q["accepted"] == sum(r["accepted"] == "1" for r in rows)
    if q["accepted"]:
        assert q["precision"] == pytest.approx(q["accepted_correct"] / q["accepted"])


def test_map_build_moves_and_localizes_another_drive(tmp_path, loc_run, loop_recording,
                                                     loop_recording_again) -> None:
    built = tmp_path / "built" / "map"
    threshold = {"threshold": -0.5, "score": "native", "method": "standard",
                 "tables": [str(tmp_path / "results" / "queries.csv")]}
    (tmp_path / "threshold.json").write_text(json.dumps(threshold))
    assert main(["map", "build", "--method", "standard", "--runs", str(loc_run), "--input",
                 str(loop_recording), "--format", "kitti", "--out", str(built), "--threshold",
                 str(tmp_path / "threshold.json"), "-q"]) == 0
    assert str(tmp_path) not in (built / "bundle.json").read_text()  # nothing absolute
    moved = tmp_path / "robot" / "map"
    shutil.copytree(built, moved)
    shutil.rmtree(tmp_path / "built")
    out = tmp_path / "loc"
    assert main(["localize", "--map", str(moved), "--input", str(loop_recording_again),
                 "--format", "kitti", "--out", str(out), "--k", "2", "-q"]) == 0
    rows = _rows(out / "closures.csv")
    assert len(rows) > 10 and all(r["match_1"] and r["match_2"] for r in rows)
    table = QueryTable.from_csv(out / "evaluation" / "queries.csv")
    assert set(table.protocol) == {"cross_run"} and len(table) == len(rows)
    by_scan = {f"scan/{r['scan']}": f"map/{r['match_1']}" for r in rows}
    assert all(by_scan[q] == t for q, t in zip(table.query_path, table.top1_path))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["mode"] == "localize" and summary["map_entries"] > 10
    # the same drive of the same road: most scans find their own place
    assert summary["closures"]["top1_correct"] >= 0.5 * len(rows)


@pytest.mark.parametrize("args, why", [
    (["loop-closure", "--device", "tpu"], "unknown device 'tpu'"),
    (["loop-closure", "--exclude-seconds", "-5"], "must be >= 0"),
    (["loop-closure", "--k", "0"], "must be at least 1"),
    (["localize", "--map", "nowhere"], "not a map bundle"),
    (["map", "build", "--format", "mulran"], "not a MulRan run"),
])
def test_bad_command_lines_exit_2_on_one_line(args, why, loc_run, loop_recording, tmp_path,
                                              capsys) -> None:
    base = {"--method": "standard", "--runs": str(loc_run), "--input": str(loop_recording),
            "--format": "kitti", "--out": str(tmp_path / "o")}
    if args[0] == "localize":
        base = {k: v for k, v in base.items() if k not in ("--method", "--runs")}
    head = 2 if args[0] == "map" else 1
    given = dict(zip(args[head::2], args[head + 1::2]))
    argv = args[:head]
    for key, value in {**base, **given}.items():
        argv += [key, value]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert why in err and "\n" not in err and "Traceback" not in err

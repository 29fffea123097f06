"""Verified loop closure through the command line on a generated raw recording: the closures
carry relative poses that agree with the poses, calibration and `--threshold` work on the
verified score, the pose graph parses back to the accepted closures, and no pose is read but
for scoring and gravity."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from localize_helpers import make_run, write_loop

from ualpr.cli import main
from ualpr.evaluation.table import QueryTable
from ualpr.localize.posegraph import g2o_information, read_pose_graph
from ualpr.localize.session import EVIDENCE_COLUMNS, POSE_COLUMNS
from ualpr.localize.verified import relative_pose_error


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    return write_loop(tmp_path_factory.mktemp("vloop") / "kitti", laps=2.2)


def _closure(recording: Path, out: Path, *extra: str) -> int:
    return main(["loop-closure", "--method", "scancontext", "--input", str(recording),
                 "--format", "kitti", "--out", str(out), "--exclude-seconds", "20",
                 "--verify", "--k", "3", "-q", *extra])


@pytest.fixture(scope="module")
def verified(recording, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("verified") / "lc"
    assert _closure(recording, out) == 0
    return out


def test_verified_closures_carry_poses_that_agree_with_the_drive(verified, recording) -> None:
    from ualpr.data.raw import read_recording

    rows = _rows(verified / "closures.csv")
    assert list(rows[0])[-(3 + len(EVIDENCE_COLUMNS) + 16):] == [
        "method_match", "method_uncertainty", *EVIDENCE_COLUMNS, *POSE_COLUMNS, "status"]
    rec = read_recording("kitti", recording)
    xy = rec.positions()
    checked = 0
    for i, r in enumerate(rows):
        if not r["match_1"]:
            continue
        j = int(r["match_1"])
        t = np.array([float(r[c]) for c in POSE_COLUMNS]).reshape(4, 4)
        np.testing.assert_allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3), atol=1e-6)
        assert float(r["uncertainty"]) == pytest.approx(1.0 - float(r["score"]), abs=1e-5)
        if np.hypot(*(xy[i] - xy[j])) <= 10.0 and float(r["score"]) > 0.5:
            truth = np.linalg.inv(rec.poses[i]) @ rec.poses[j]
            t_err, r_err = relative_pose_error(t, truth)
            assert t_err < 0.5 and r_err < 2.0
            checked += 1
    assert checked >= 10
    summary = json.loads((verified / "summary.json").read_text())
    assert summary["poses_used"] == {"scoring": True, "heading": False, "gravity": True}
    detection = summary["detection"]
    assert detection["recall@100%precision"] > 50 and detection["max_f1"] > 50
    assert summary["verified"]["candidates_per_scan"] > 3
    # the protocol's table is the verified ranking's
    table = QueryTable.from_csv(verified / "evaluation" / "queries.csv")
    by_scan = {r["scan"]: (r["match_1"], r["uncertainty"]) for r in rows}
    for path, top1, u in zip(table.query_path, table.top1_path, table.uncertainty):
        assert by_scan[path][0] == top1 and float(by_scan[path][1]) == pytest.approx(u)


def test_a_threshold_calibrated_on_verified_closures_accepts_and_writes_the_pose_graph(
        verified, recording, tmp_path) -> None:
    assert main(["calibrate", str(verified / "evaluation" / "queries.csv"), "--target", "0.9",
                 "--delta", "0.2", "--out", str(tmp_path / "cal")]) == 0
    threshold = tmp_path / "cal" / "threshold.json"
    assert json.loads(threshold.read_text())["score"] == "verified"
    out, graph = tmp_path / "lc", tmp_path / "closures.g2o"
    assert _closure(recording, out, "--threshold", str(threshold),
                    "--pose-graph", str(graph)) == 0
    rows = _rows(out / "closures.csv")
    accepted = {i: r for i, r in enumerate(rows) if r["accepted"] == "1"}
    assert accepted and all(r["p_correct"] for r in accepted.values())
    edges = read_pose_graph(graph)
    assert [(i, j) for i, j, _, _ in edges] == [(i, int(r["match_1"]))
                                                for i, r in accepted.items()]
    for i, _, t, info in edges:
        want = np.array([float(accepted[i][c]) for c in POSE_COLUMNS]).reshape(4, 4)
        np.testing.assert_allclose(t, want, atol=1e-6)
        np.testing.assert_allclose(info, info.T)
        assert np.linalg.eigvalsh(info).min() > 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["verified"]["pose_errors"]["accepted"]["count"] == len(accepted)
    assert summary["calibration"]["figure"] == "reliability.png"
    assert (out / "reliability.png").is_file()
    # thresholds stay with their kind of closure
    err = tmp_path / "lc_plain"
    assert main(["loop-closure", "--method", "scancontext", "--input", str(recording),
                 "--format", "kitti", "--out", str(err), "--threshold", str(threshold),
                 "-q"]) == 2


def test_the_information_matrix_reorders_and_scales_the_hessian() -> None:
    rng = np.random.default_rng(0)
    a = rng.normal(size=(6, 6))
    hessian = a @ a.T  # (rotation, translation)
    info = g2o_information(hessian)
    np.testing.assert_allclose(info[:3, :3], hessian[3:, 3:])  # translation first
    np.testing.assert_allclose(info[3:, 3:], 4 * hessian[:3, :3])  # q = theta / 2
    np.testing.assert_allclose(info[:3, 3:], 2 * hessian[3:, :3])


def test_a_map_aligned_network_is_refused_rather_than_given_the_heading(
        recording, tmp_path) -> None:
    from ualpr.data.recipe import InputRecipe

    run = make_run(tmp_path / "run", recipe=InputRecipe(frame="map-aligned", source="tests"))
    code = main(["loop-closure", "--method", "standard", "--runs", str(run), "--input",
                 str(recording), "--format", "kitti", "--out", str(tmp_path / "lc"),
                 "--verify", "--device", "cpu", "-q"])
    assert code == 2

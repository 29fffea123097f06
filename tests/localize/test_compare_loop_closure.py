"""The loop-closure comparison and its MapClosures peer (benchmarks/): closures between local
maps become answers per scan by the peer's own estimates (the nearest eligible scan of the
matched map, none beyond the revisit radius, the best closure first), unanswered scans cost
recall and never precision, its own-unit figures judge closures by the poses, the docs
render its rows and the goal; slow: the whole comparison with the peer on a tiny recording
(skipped without the `peers` extra)."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from ualpr.data.raw import Recording
from ualpr.errors import UalprError

REPO = Path(__file__).resolve().parents[2]


def _load(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def compare():
    return _load("compare_loop_closure", REPO / "benchmarks" / "compare_loop_closure.py")


@pytest.fixture(scope="module")
def peer(compare):
    return compare.peer()


def _pose(x: float, y: float, yaw: float = 0.0) -> np.ndarray:
    p = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    p[:2, :2] = [[c, -s], [s, c]]
    p[:2, 3] = x, y
    return p


def _drive() -> Recording:
    """Scans 10 s apart: 0-4 east along y = 0, 5-9 far away, 10-14 back over 0-4 (1 m aside,
    driven the other way)."""
    xy = ([(10.0 * i, 0.0, 0.0) for i in range(5)] + [(100.0 + 10 * i, 50.0, 0.0)
                                                      for i in range(5)]
          + [(40.0 - 10 * i, 1.0, np.pi) for i in range(5)])
    poses = np.stack([_pose(*p) for p in xy])
    n = len(poses)
    return Recording("drive", Path("drive"), "kitti", 10.0 * np.arange(n),
                     [Path(f"{i:06d}.bin") for i in range(n)], poses)


def _run(peer, rec: Recording, closures: list) -> object:
    """The peer's run with perfect odometry and three local maps: 0-4, 4-9, 9-14."""
    maps = [peer.LocalMap(0, 5), peer.LocalMap(4, 10), peer.LocalMap(9, 15)]
    return peer.PeerRun(rec.poses.copy(), maps, closures, np.full(len(rec), 0.01),
                        {"map_closures": {"inliers_threshold": 5}})


def _true(rec: Recording, run, reference: int, query: int) -> np.ndarray:
    return np.linalg.inv(rec.poses[run.maps[query].start]) @ rec.poses[run.maps[reference].start]


def test_a_closure_answers_the_scans_it_places_near_the_matched_map(peer) -> None:
    rec = _drive()
    run = _run(peer, rec, [])
    run.closures.append(peer.Closure(0, 2, 12, _true(rec, run, 0, 2)))
    top, inliers = peer.scan_answers(run, rec, exclude_s=30.0, radius_m=10.0)
    # the query map holds scans 4-14: 10-14 land 1 m beside 4..0; 4-9 land nowhere near an
    # eligible scan of the reference map (0-4), so they get no answer
    assert top[10:].tolist() == [4, 3, 2, 1, 0]
    assert (inliers[10:] == 12).all()
    assert (top[:10] == -1).all() and (inliers[:10] == 0).all()


def test_the_best_closure_answers_first_and_a_wrong_pose_gives_wrong_answers(peer) -> None:
    rec = _drive()
    run = _run(peer, rec, [])
    shifted = _true(rec, run, 0, 2) @ _pose(20.0, 0.0)  # places every query scan 20 m off
    run.closures += [peer.Closure(0, 2, 7, shifted), peer.Closure(0, 2, 9, _true(rec, run, 0, 2))]
    top, inliers = peer.scan_answers(run, rec, 30.0, 10.0)
    assert top[10:].tolist() == [4, 3, 2, 1, 0] and (inliers[10:] == 9).all()
    run.closures[1] = peer.Closure(0, 2, 5, _true(rec, run, 0, 2))
    top, inliers = peer.scan_answers(run, rec, 30.0, 10.0)
    # the shifted closure now answers first, 20 m off, wherever it places a scan within 10 m
    # of the reference map's; the right one answers the rest
    assert top[10:13].tolist() == [2, 1, 0] and (inliers[10:13] == 7).all()
    assert top[13:].tolist() == [1, 0] and (inliers[13:] == 5).all()


def test_unanswered_scans_cost_recall_but_never_precision(peer) -> None:
    rec = _drive()
    run = _run(peer, rec, [])
    m = peer.scan_metrics(run, rec, 30.0, 10.0)
    assert (m["queries"], m["revisits"], m["answered"]) == (11, 5, 0)
    assert m["recall@1"] == m["recall@100%precision"] == m["max_f1"] == m["closure_ap"] == 0.0
    run.closures.append(peer.Closure(0, 2, 12, _true(rec, run, 0, 2)))
    m = peer.scan_metrics(run, rec, 30.0, 10.0)
    assert m["answered"] == 5
    assert m["recall@1"] == m["recall@100%precision"] == m["max_f1"] == m["closure_ap"] == 100.0


def test_own_unit_judges_closures_by_the_poses(peer) -> None:
    rec = _drive()
    run = _run(peer, rec, [])
    wrong = _true(rec, run, 0, 2) @ _pose(30.0, 0.0)
    run.closures += [peer.Closure(0, 2, 12, _true(rec, run, 0, 2)), peer.Closure(0, 2, 4, wrong)]
    u = peer.own_unit(run, rec, 30.0, 10.0)
    assert (u["local_maps"], u["candidates"], u["candidates_right"]) == (3, 2, 1)
    assert (u["accepted"], u["accepted_right"]) == (1, 1)
    # maps 0 and 1 both hold scan 4, which scan 10 revisits
    assert (u["place_pairs"], u["found_pairs"]) == (2, 1)
    assert u["accepted_translation_error_median_m"] == pytest.approx(0.0, abs=1e-9)
    assert u["odometry_error_per_map_median_percent"] == pytest.approx(0.0, abs=1e-9)
    assert [c["right"] for c in u["closures"]] == [True, False]


def test_the_peer_without_its_extra_says_how_to_install_it(peer, monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "map_closures", None)
    with pytest.raises(UalprError, match=r"ualpr\[peers\]"):
        peer.run_map_closures(_drive())
    monkeypatch.setattr(importlib.util, "find_spec", lambda name: None)
    assert not peer.available()


def test_recordings_are_named_by_their_dataset(compare, tmp_path) -> None:
    seq = tmp_path / "os1-64_fig8" / "sequences"
    assert compare.recording_name(str(seq / "00")) == "os1-64_fig8"
    assert compare.recording_name(str(seq / "03")) == "os1-64_fig8/03"
    assert compare.recording_name(str(tmp_path / "HKU_1")) == "HKU_1"


def _row(configuration: str, r100: float, ms: float) -> dict:
    return {"configuration": configuration, "recall@1": 90.0, "recall@100%precision": r100,
            "max_f1": 90.0, "closure_ap": 90.0, "auroc": 90.0, "ms_per_scan": ms,
            "ms_per_scan_mean": ms}


def test_the_docs_render_the_peer_and_the_goal_against_it(tmp_path, monkeypatch) -> None:
    tool = _load("render_docs", REPO / "tools" / "render_docs.py")
    own = {"local_maps": 19, "scans_per_map_median": 102.0, "candidates": 49,
           "candidates_right": 29, "accepted": 19, "accepted_right": 18, "place_pairs": 26,
           "found_pairs": 15, "accepted_translation_error_median_m": 1.5,
           "accepted_rotation_error_median_deg": 3.3, "odometry_error_per_map_median_percent": 4.9}
    doc = {"protocol": {"exclude_s": 30.0, "revisit_m": 10.0}, "verify": "default",
           "recordings": {"vlp16_fig8": [_row("Scan Context", 80.0, 50.0),
                                         _row("Scan Context, verified", 95.0, 200.0),
                                         {**_row("MapClosures", 40.0, 150.0), "own_unit": own}],
                          "avia_fig8": [_row("Scan Context, verified", 30.0, 100.0),
                                        {**_row("MapClosures", 45.0, 150.0), "own_unit": own}]}}
    path = tmp_path / "loop_closure.json"
    path.write_text(json.dumps(doc))
    monkeypatch.setattr(tool, "LOOP_CLOSURE", path)
    text = tool.verified_loop_closure({})
    assert "| vlp16_fig8 | MapClosures | 90.0 | 40.0 |" in text
    assert "18 right" in text and "15 of the 26 pairs" in text
    assert ("vlp16_fig8 (Scan Context, verified): recall at 100% precision 95.0 against 40.0 "
            "(met), 200.0 against 150.0 ms per scan (missed by 50.0 ms)") in text
    assert "30.0 against 45.0 (missed by 15.0 points), 100.0 against 150.0 ms per scan (met)" \
        in text


@pytest.mark.slow
def test_the_comparison_with_the_peer_on_a_tiny_recording(compare, peer, tmp_path) -> None:
    if not peer.available():
        pytest.skip(f"MapClosures is not installed (the `peers` extra: {peer.INSTALL})")
    from ualpr.cli import main as ualpr

    out = tmp_path / "tiny"
    assert ualpr(["generate", "--recording", "kitti", "--route", "figure-eight",
                  "--length-m", "500", "--laps", "1", "--spacing-m", "10", "--sensor", "vlp16",
                  "--out", str(out), "-q"]) == 0
    result = tmp_path / "lc.json"
    assert compare.main([str(out / "sequences" / "00"), "--peers", "--write", str(result)]) == 0
    doc = json.loads(result.read_text())
    rows = doc["recordings"]["tiny"]
    assert [r["configuration"] for r in rows] == ["Scan Context", "Scan Context, verified",
                                                  "MapClosures"]
    ours, theirs = rows[1], rows[2]
    assert (theirs["queries"], theirs["revisits"]) == (ours["queries"], ours["revisits"])
    for key in ("recall@1", "recall@100%precision", "max_f1", "closure_ap", "ms_per_scan",
                "ms_per_scan_mean"):
        assert 0.0 <= theirs[key] <= 100.0 or key.startswith("ms"), key
    assert 0 <= theirs["answered"] <= theirs["queries"]
    u = theirs["own_unit"]
    assert u["local_maps"] >= 1 and u["accepted"] <= u["candidates"] == len(u["closures"])
    assert u["found_pairs"] <= u["place_pairs"]
    assert theirs["shipped"]["map_closures"]["inliers_threshold"] == 5

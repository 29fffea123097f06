"""`ualpr prepare` from the command line: a prepared set, its printed summary, and exit code 2
with the file named for bad input."""

from __future__ import annotations

import json
import re

import pytest

from ualpr.cli import main
from ualpr.data.sets import load_cross_run_set, load_insession_set
from ualpr.data.synthetic.lidar import LidarConfig
from ualpr.data.synthetic.recordings import (
    DriveConfig,
    simulate_drive,
    write_generic,
    write_kitti,
    write_mulran,
)

LIDAR = LidarConfig(beams=16, columns=256)


def test_prepare_in_session_kitti(tmp_path, capsys):
    cfg = DriveConfig(radius_m=25.0, laps=1.3, step_m=5.0)
    seq = write_kitti(tmp_path / "kitti", "03", simulate_drive(cfg, LIDAR))
    rc = main(["prepare", "kitti", "--input", str(seq), "--out", str(tmp_path / "out"),
               "--protocol", "in-session", "--exclude-seconds", "20", "--revisit-m", "10",
               "--min-points", "200", "--workers", "2", "--quiet"])
    out = capsys.readouterr().out
    assert rc == 0
    assert "scans found: 41" in out and "skipped: none" in out and "revisits:" in out
    s = load_insession_set(tmp_path / "out" / "03_evaluation_database.pickle")
    assert len(s.scans) == 41
    summary = json.loads((tmp_path / "out" / "prepare_summary.json").read_text())
    assert summary["name"] == "03" and summary["options"]["exclude_s"] == 20.0
    assert summary["revisits"] > 0 and (tmp_path / "out" / "training_queries_03.pickle").exists()


def test_prepare_cross_run_generic_two_inputs(tmp_path, capsys):
    inputs = []
    for r in range(2):
        cfg = DriveConfig(radius_m=25.0, laps=1.0, step_m=5.0, start_angle=0.5 * r)
        inputs.append(str(write_generic(tmp_path / "raw", f"drive{r}",
                                        simulate_drive(cfg, LIDAR, seed=r), suffix=".pcd")))
    rc = main(["prepare", "generic", "-i", *inputs, "-o", str(tmp_path / "out"),
               "--protocol", "cross-run", "--name", "campus", "--min-points", "200", "-q"])
    assert rc == 0
    s = load_cross_run_set(tmp_path / "out" / "campus_evaluation_database.pickle",
                           tmp_path / "out" / "campus_evaluation_query.pickle")
    assert s.num_runs == 2 and all(len(r) > 5 for r in s.database)
    assert "queries with a match in another run" in capsys.readouterr().out


@pytest.mark.parametrize("damage,message", [
    ("truncate", r"Ouster/\d+\.bin: \d+ bytes is not a multiple of 16"),
    ("disorder", r"scan_poses\.csv: line \d+: timestamps out of order"),
])
def test_bad_input_exit_2_naming_the_file(tmp_path, capsys, damage, message):
    cfg = DriveConfig(radius_m=25.0, laps=0.4, step_m=5.0, start_time_s=1.6e9)
    run = write_mulran(tmp_path, "R1", simulate_drive(cfg, LIDAR))
    if damage == "truncate":
        scan = sorted((run / "Ouster").glob("*.bin"))[2]
        scan.write_bytes(scan.read_bytes()[:-6])
    else:
        rows = (run / "scan_poses.csv").read_text().splitlines()
        rows[1], rows[4] = rows[4], rows[1]
        (run / "scan_poses.csv").write_text("\n".join(rows) + "\n")
    rc = main(["prepare", "mulran", "--input", str(run), "--out", str(tmp_path / "out"), "-q",
               "--min-points", "200"])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith("ualpr prepare: error: ") and len(err.strip().splitlines()) == 1
    assert re.search(message, err), err
    assert not list((tmp_path / "out").glob("*.pickle"))


@pytest.mark.parametrize("layout", ["kitti", "mulran", "generic"])
def test_a_generated_recording_is_what_prepare_reads(tmp_path, layout):
    from ualpr.data.raw import discover_recordings, read_recording

    assert main(["generate", "--recording", layout, "--laps", "0.3", "--out",
                 str(tmp_path / "rec")]) == 0
    found = discover_recordings(layout, [tmp_path / "rec"])
    assert len(found) == 1
    rec = read_recording(layout, found[0])
    assert len(rec.timestamps) >= 5 and rec.load(rec.paths[0]).shape[1] == 4

"""A stream of scans that never stops the robot: bad scans interleaved with a clean drive get a
status of their own, never join the map, and leave every clean scan's row as the clean run's."""

from __future__ import annotations

import csv
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from ualpr.data.raw import load_scan, read_recording
from ualpr.errors import DataFormatError
from ualpr.localize import Localizer
from ualpr.localize.session import loop_closure, write_session

BAD = {  # what a robot's stream can hand over, and the status it must get
    "empty": (np.zeros((0, 4), np.float32), "empty"),
    "nan": (np.full((500, 4), np.nan, np.float32), "refused"),
    "origin": (np.zeros((500, 4), np.float32), "refused"),
    "huge": (np.ones((2_000_000, 4), np.float32), "2000000 points"),
    "columns": (None, "unreadable"),
}


def _noisy(clean):
    """The clean recording with bad scans between its scans (and a repeated and a backwards
    timestamp); returns it and the positions of the clean scans in it."""
    clean_loader = clean.loader

    def load(path: Path) -> np.ndarray:
        kind = path.name.split(".")[0]
        if kind in BAD:
            if BAD[kind][0] is None:
                raise DataFormatError(f"{path}: expected 4 columns, found 3")
            return BAD[kind][0]
        return (clean_loader or load_scan)(path)

    times, paths, poses, where = [], [], [], []
    bad = list(BAD) + ["repeat", "backwards"]
    for i in range(len(clean)):
        if i % 5 == 3 and bad:
            kind = bad.pop(0)
            t = {"repeat": clean.timestamps[i - 1], "backwards": clean.timestamps[i - 1] - 5.0
                 }.get(kind, (clean.timestamps[i - 1] + clean.timestamps[i]) / 2)
            times.append(t)
            paths.append(clean.paths[i - 1] if kind in ("repeat", "backwards")
                         else clean.root / f"{kind}.bin")
            poses.append(clean.poses[i - 1])
        where.append(len(paths))
        times.append(clean.timestamps[i])
        paths.append(clean.paths[i])
        poses.append(clean.poses[i])
    noisy = replace(clean, timestamps=np.array(times), paths=paths, poses=np.stack(poses),
                    loader=load)
    return noisy, where


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_bad_scans_get_a_status_and_leave_the_clean_rows_alone(loop_recording, tmp_path):
    clean = read_recording("kitti", loop_recording)
    noisy, where = _noisy(clean)
    outs = {}
    for name, rec in (("clean", clean), ("noisy", noisy)):
        loc = Localizer.from_runs("scancontext", [], device="cpu")
        result = loop_closure(loc, rec, exclude_s=20.0, k=3, progress=False)
        outs[name] = tmp_path / name
        write_session(outs[name], result, loc, radius_m=10.0, arguments={})
        assert len(loc) == len(clean)  # a bad scan never joins the map
    clean_rows = _rows(outs["clean"] / "closures.csv")
    noisy_rows = _rows(outs["noisy"] / "closures.csv")
    assert len(noisy_rows) == len(clean_rows) + len(BAD) + 2
    for i, j in enumerate(where):
        assert noisy_rows[j] == clean_rows[i]
    statuses = [r["status"] for j, r in enumerate(noisy_rows) if j not in set(where)]
    for (kind, (_, expected)), status in zip(BAD.items(), statuses, strict=False):
        assert status.startswith(expected) or expected in status, (kind, status)
    assert statuses[-2:] == ["timestamp not after the previous scan's"] * 2
    assert all(r["match_1"] == "" and r["accepted"] == "0" for j, r in enumerate(noisy_rows)
               if j not in set(where))
    summary = json.loads((outs["noisy"] / "summary.json").read_text())
    assert summary["status"]["ok"] == len(clean_rows)
    assert sum(summary["status"].values()) == len(noisy_rows)
    assert (summary["metrics"] == json.loads((outs["clean"] / "summary.json").read_text())
            ["metrics"])


@pytest.fixture(scope="module")
def loop_recording(tmp_path_factory) -> Path:
    from localize_helpers import write_loop

    return write_loop(tmp_path_factory.mktemp("stream") / "kitti", laps=1.6)

"""Shared test fixtures.

The format fixtures live outside the repository, in `<repo>/../shared/fixtures`; tests that need
them skip in a plain clone, and each has an in-code twin that does not."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

FIXTURES = Path(__file__).resolve().parents[1] / ".." / "shared" / "fixtures"


@pytest.fixture
def fixtures_dir() -> Path:
    """The shared format fixtures folder; skips the test when it is absent."""
    if not (FIXTURES / "pointnetvlad_tiny").is_dir():
        pytest.skip(f"format fixtures not found at {FIXTURES}")
    return FIXTURES.resolve()


def make_pointnetvlad_dataset(root: Path, num_runs: int = 3, per_run: int = 6,
                              seed: int = 0) -> list[str]:
    """A tiny PointNetVLAD-layout dataset in code: `oxford/<run>/pointcloud_20m/<ts>.bin` plus
    `pointcloud_locations_20m.csv` per run, submaps every ~12 m along one road. Returns the runs."""
    import numpy as np

    from ualpr.data.formats import Locations, write_locations_csv, write_pointnetvlad_bin

    rng = np.random.default_rng(seed)
    runs = []
    for r in range(num_runs):
        run = f"oxford/2015-0{r + 1}-01-00-00-00"
        ts = 1400000000000000 + r * 10**10 + np.arange(per_run) * 2_000_000
        north = 5735700.0 + 12.0 * np.arange(per_run) + rng.normal(0, 3, per_run)
        east = 619900.0 + rng.normal(0, 3, per_run)
        for t in ts:
            write_pointnetvlad_bin(root / run / "pointcloud_20m" / f"{t}.bin",
                                   rng.uniform(-1, 1, (4096, 3)))
        write_locations_csv(root / run / "pointcloud_locations_20m.csv",
                            Locations(ts.astype(np.int64), north, east))
        runs.append(run)
    return runs


@pytest.fixture
def pnv_dataset(tmp_path: Path):
    """An in-code cross-run benchmark folder: submaps, CSVs and the two evaluation pickles."""
    from types import SimpleNamespace

    from ualpr.data.build import build_cross_run_set, read_run_folder, write_cross_run_set

    root = tmp_path / "data"
    runs = make_pointnetvlad_dataset(root)
    s = build_cross_run_set("toy", root, [read_run_folder(root, r) for r in runs])
    db, q = write_cross_run_set(s, root)
    return SimpleNamespace(root=root, runs=runs, set=s, database_pickle=db, query_pickle=q)


# --------------------------------------------------------------------------- the fuzz suite
def _fuzz_cases() -> dict[str, int]:
    fuzzing = sys.modules.get("fuzzing")  # tests/fuzz/fuzzing.py, once a fuzz test ran
    return dict(getattr(fuzzing, "CASES", {}) or {})


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    """With UALPR_FUZZ_MIN_CASES set (`make fuzz`, CI), fewer generated cases fail the run:
    a strategy that stops early must not pass for a fuzz run of the promised size."""
    minimum = int(os.environ.get("UALPR_FUZZ_MIN_CASES") or 0)
    if minimum and sum(_fuzz_cases().values()) < minimum and exitstatus == 0:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


def pytest_terminal_summary(terminalreporter, exitstatus: int, config: pytest.Config) -> None:
    cases = _fuzz_cases()
    if not cases:
        return
    total = sum(cases.values())
    minimum = int(os.environ.get("UALPR_FUZZ_MIN_CASES") or 0)
    short = " - TOO FEW, the run fails" if total < minimum else ""
    terminalreporter.write_line(
        f"fuzz: {total} generated cases" + (f" (at least {minimum} required{short})"
                                            if minimum else "")
        + ": " + ", ".join(f"{k} {v}" for k, v in sorted(cases.items())))


@pytest.fixture
def kept_figures(monkeypatch):
    """The matplotlib figures the code under test closes, kept open (and drawn) so a test can
    look at their artists; closed for real afterwards."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kept: list = []
    close = plt.close

    def keep(fig=None) -> None:
        fig.canvas.draw()
        kept.append(fig)

    monkeypatch.setattr(plt, "close", keep)
    yield kept
    for fig in kept:
        close(fig)

"""Fixtures of the localisation tests (helpers in localize_helpers.py)."""

from __future__ import annotations

from pathlib import Path

import pytest
from localize_helpers import make_run, write_loop


@pytest.fixture(scope="session")
def loc_run(tmp_path_factory) -> Path:
    return make_run(tmp_path_factory.mktemp("locrun") / "run")


@pytest.fixture(scope="session")
def loop_recording(tmp_path_factory) -> Path:
    return write_loop(tmp_path_factory.mktemp("loop") / "kitti")


@pytest.fixture(scope="session")
def loop_recording_again(tmp_path_factory) -> Path:
    """Another drive of the same road (other sensor noise), for a map of the first."""
    return write_loop(tmp_path_factory.mktemp("loop2") / "kitti", laps=1.0, seed=1)

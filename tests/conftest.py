"""Shared test fixtures.

The format fixtures live outside the repository, in `<repo>/../shared/fixtures`; tests that need
them skip in a plain clone, and each has an in-code twin that does not."""

from __future__ import annotations

from pathlib import Path

import pytest

FIXTURES = Path(__file__).resolve().parents[1] / ".." / "shared" / "fixtures"


@pytest.fixture
def fixtures_dir() -> Path:
    """The shared format fixtures folder; skips the test when it is absent."""
    if not (FIXTURES / "pointnetvlad_tiny").is_dir():
        pytest.skip(f"format fixtures not found at {FIXTURES}")
    return FIXTURES.resolve()

"""The run-time table: every method timed in one run, ratios to Standard on the last line."""

from __future__ import annotations

import json

import pytest

from ualpr.cli import main
from ualpr.methods.runtime import DEFAULT_ROWS, measure_runtime, ratios

pytest.importorskip("ualpr.models.minkloc3d")

TINY = {"quantization_step": 0.05, "planes": [8, 8, 8], "output_dim": 16}


def test_measure_runtime_times_every_method(capsys: pytest.CaptureFixture[str]) -> None:
    from ualpr.methods.runtime import synthetic_clouds

    rows = measure_runtime(model_kwargs=TINY, clouds=synthetic_clouds(8, 256), database_size=50,
                           queries=1, rounds=1, warmup=1)
    assert [r.label for r in rows] == [label for label, _, _ in DEFAULT_ROWS]
    assert all(r.ms_per_query > 0 and r.samples == 1 for r in rows)
    assert set(ratios(rows)) == {"ratio_ppe", "ratio_stun", "ratio_dropout5", "ratio_ensemble5"}


def test_runtime_command_ends_with_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["runtime", "--methods", "standard", "ensemble:2", "--queries", "1",
                 "--rounds", "1", "--database-size", "20", "--points", "128"]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert set(json.loads(last)) == {"ratio_ensemble2"}

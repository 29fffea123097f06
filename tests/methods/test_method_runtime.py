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
    assert all(r.ms_per_query_p25 == r.ms_per_query == r.ms_per_query_p75 for r in rows)
    assert {r.device for r in rows} == {"cpu"}
    assert set(ratios(rows)) == {"ratio_ppe", "ratio_stun", "ratio_dropout5", "ratio_ensemble5"}


def test_runtime_command_ends_with_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["runtime", "--methods", "standard", "ensemble:2", "--queries", "1",
                 "--rounds", "1", "--database-size", "20", "--points", "128"]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert set(json.loads(last)) == {"ratio_ensemble2"}


def test_rows_build_the_network_their_method_trains(monkeypatch: pytest.MonkeyPatch) -> None:
    """A row's model-kwarg overrides (a wider packed ensemble) reach the timed network."""
    from ualpr.methods import runtime
    from ualpr.methods.runtime import synthetic_clouds

    built = []
    real = runtime.network_factory

    def spy(model, kwargs):
        make = real(model, kwargs)

        def wrapped(seed, **kw):
            net = make(seed, **kw)
            built.append((kw, net.output_dim))
            return net

        return wrapped

    wide = {"planes": [8, 16, 16], "output_dim": 32}
    monkeypatch.setattr(runtime, "network_factory", spy)
    rows = measure_runtime([("standard", "standard", 1), ("packed2", "packed", 2, wide)],
                           model_kwargs=TINY, clouds=synthetic_clouds(8, 256),
                           database_size=20, queries=1, rounds=1, warmup=1)
    assert [r.label for r in rows] == ["standard", "packed2"]
    assert ({**wide, "groups": 2}, 32) in built and ({}, 16) in built


def test_the_spread_is_the_interquartile_range_of_the_queries() -> None:
    from ualpr.methods.runtime import synthetic_clouds

    (row,) = measure_runtime([("standard", "standard", 1)], model_kwargs=TINY,
                             clouds=synthetic_clouds(8, 256), database_size=20, queries=3,
                             rounds=2, warmup=1, device="cpu")
    assert row.samples == 6 and row.device == "cpu"
    assert 0 < row.ms_per_query_p25 <= row.ms_per_query <= row.ms_per_query_p75

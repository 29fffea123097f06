"""A new method is one file and one config, with no edit elsewhere: the benchmark trains,
evaluates, times and reports `tests/benchmark/example_method/entropy.py` end to end."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import yaml

from ualpr.benchmark.runner import run_benchmark
from ualpr.evaluation.table import QueryTable

REPO = Path(__file__).resolve().parents[2]
EXAMPLE = Path(__file__).resolve().parent / "example_method"


def test_a_method_of_ones_own_runs_through_the_whole_benchmark(tmp_path) -> None:
    worlds = yaml.safe_load((REPO / "configs" / "worlds" / "smoke.yaml").read_text())
    worlds["environments"] = [e for e in worlds["environments"] if e["name"] == "smoke_town"]
    (tmp_path / "worlds.yaml").write_text(yaml.safe_dump(worlds))
    train = yaml.safe_load((REPO / "configs" / "train" / "minkloc3d_smoke.yaml").read_text())
    train["train"].update(epochs=2, milestones=[])
    (tmp_path / "train.yaml").write_text(yaml.safe_dump(train))
    config = {
        "name": "plugin", "data": {"worlds": "worlds.yaml"}, "network": "train.yaml",
        "train_on": ["smoke_town"], "test_on": ["smoke_town", "smoke_town_01"],
        "methods": {"standard": {}, "standard+entropy": {"config": str(EXAMPLE / "entropy.yaml")}},
        "runtime": {"database": 50, "queries": 2, "rounds": 1},
        "intervals": {"resamples": 100},
    }
    (tmp_path / "bench.yaml").write_text(yaml.safe_dump(config))
    out = tmp_path / "out"
    run_benchmark(tmp_path / "bench.yaml", out, progress=False, log=lambda _: None)

    with open(out / "tables" / "table1_native.csv") as f:
        rows = {r["method"]: r for r in csv.DictReader(f)}
    assert set(rows) == {"standard", "standard+entropy"}
    results = json.loads((out / "results.json").read_text())
    cell = results["cells"]["smoke_town"]["standard+entropy"]["smoke_town"]
    assert cell["degeneracy"]["checked"] and "auroc_vs_standard_ci" in cell
    assert {r["name"] for r in json.loads((out / "runtime.json").read_text())} == {
        "standard", "standard+entropy"}
    # it ranks like Standard and scores by its own uncertainty: an entropy over 10 places
    table = QueryTable.from_csv(out / "results" / "smoke_town" / "standard+entropy" /
                                "smoke_town" / "queries.csv")
    same = QueryTable.from_csv(out / "results" / "smoke_town" / "standard" / "smoke_town" /
                               "queries.csv")
    np.testing.assert_array_equal(table.top1_index, same.top1_index)  # ranks like Standard
    assert not np.allclose(table.uncertainty, table.uncertainty_similarity)
    assert (table.uncertainty >= 0).all() and (table.uncertainty <= np.log(10) + 1e-9).all()

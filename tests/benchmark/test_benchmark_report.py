"""The report builder's Figure 4 table with an undefined metric (AuROC of a set without errors)."""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

from ualpr.benchmark.report import _architectures

REPO = Path(__file__).resolve().parents[2]


def test_architectures_table_and_figure_take_undefined_metrics(tmp_path) -> None:
    (tmp_path / "figures").mkdir()
    cfg = SimpleNamespace(network="configs/train/minkloc3d_smoke.yaml", path=lambda p: REPO / p)
    runner = SimpleNamespace(cfg=cfg, out=tmp_path, baseline="standard", reference="ensemble")

    def cell(r1: float, auroc: float | None) -> dict:
        return {"river": {"recall@1": r1, "auroc": auroc}}

    results = {"town": {"standard": cell(80.0, 60.0), "ensemble": cell(90.0, 70.0)}}
    architectures = {"town": {"pointnetvlad": {"standard": cell(85.0, 55.0),
                                               "ensemble": cell(100.0, None)}}}
    figs, tables = _architectures(runner, results, architectures, ["river"])
    assert Path(figs[0][1]).is_file()
    (_, table), = tables
    rows = {row[1]: row[3:] for row in table.rows}
    assert rows["minkloc3d"] == [80.0, 90.0, 60.0, 70.0]
    assert rows["pointnetvlad"][:3] == [85.0, 100.0, 55.0] and math.isnan(rows["pointnetvlad"][3])

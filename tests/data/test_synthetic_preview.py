"""The world previews say what they show: units on the axes, colour bars with labels, a title,
and the legend outside the map."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ualpr.data.synthetic import preview
from ualpr.data.synthetic.config import parse_config
from ualpr.data.synthetic.plan import plan_environment

CONFIG = {"seed": 3, "sensor": {"beams": 32, "columns": 512}, "environments": [
    {"name": "t_oldtown", "style": "oldtown", "size_m": [320, 320],
     "cross_run": {"runs": 3, "reverse_runs": 1, "route_m": 260.0, "test_regions": 1,
                   "test_region_m": 110, "train_spacing_m": 12.0, "test_spacing_m": 12.0},
     "insession": {"train_sequences": 1, "test_sequences": 1, "segment_m": 400,
                   "spacing_m": 12, "pattern": ["new", "new", "revisit"]}}]}


@pytest.fixture(scope="module")
def plan():
    cfg = parse_config(CONFIG)
    return plan_environment(cfg, cfg.environments[0])


def _colorbar_labels(fig) -> list[str]:
    return [a.get_ylabel() for a in fig.axes if a.get_label() == "<colorbar>"]


def test_map_preview_has_units_a_colour_bar_a_title_and_the_legend_outside(plan,
                                                                         kept_figures):
    fig = preview.map_figure(plan)
    fig.canvas.draw()
    kept_figures.append(fig)
    ax = fig.axes[0]
    assert ax.get_xlabel().endswith("(m)") and ax.get_ylabel().endswith("(m)")
    assert ax.xaxis.get_offset_text().get_text() == ""
    assert plan.world.name in ax.get_title()
    (bar,) = _colorbar_labels(fig)
    assert "height (m)" in bar
    legend = ax.get_legend()
    labels = [t.get_text() for t in legend.get_texts()]
    assert "test regions" in labels and "tree crowns" in labels
    assert sum("/" in label for label in labels) == len([r for r in plan.runs() if r.poses])
    box, axes_box = legend.get_window_extent(), ax.get_window_extent()
    assert box.y1 <= axes_box.y0  # below the map, over none of it


def test_submap_preview_labels_units_and_colours(plan, kept_figures, monkeypatch, tmp_path):
    rng = np.random.default_rng(0)
    monkeypatch.setattr(preview, "load_submap_xyz",
                        lambda path: rng.uniform(-0.02, 0.02, (500, 3)).astype(np.float32))
    fig = preview.submaps_figure(plan, tmp_path)
    fig.canvas.draw()
    kept_figures.append(fig)
    grid = [a for a in fig.axes if a.get_label() != "<colorbar>"]
    assert len(grid) == 6
    unit = "(m)" if plan.runs()[0].suffix == ".npy" else "(normalised)"
    assert all(a.get_xlabel().endswith(unit) and a.get_ylabel().endswith(unit) for a in grid)
    top, side = _colorbar_labels(fig)
    # .npy scans are stored in the sensor frame, .bin submaps map-aligned (as Oxford's)
    sensor = plan.runs()[0].suffix == ".npy"
    assert top == f"z, height {unit}" and side == f"{'y, left' if sensor else 'y, north'} {unit}"
    assert grid[0].get_xlabel().startswith("x, forward" if sensor else "x, east")
    assert ("sensor frame" if sensor else "map-aligned") in fig.get_suptitle()
    assert fig.get_suptitle().startswith(plan.world.name)
    # one colour scale per row: the bar is right for all three submaps
    assert len({c.get_clim() for a in grid[:3] for c in a.collections}) == 1


def test_write_previews_writes_both_pictures(plan, monkeypatch, tmp_path):
    monkeypatch.setattr(preview, "load_submap_xyz",
                        lambda path: np.random.default_rng(1).uniform(-1, 1, (300, 3)))
    written = preview.write_previews([plan], tmp_path)
    assert written == ["preview/t_oldtown_map.png", "preview/t_oldtown_submaps.png"]
    for rel in written:
        assert Path(tmp_path / rel).read_bytes()[:4] == b"\x89PNG"

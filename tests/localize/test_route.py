"""The route figure on UTM-sized coordinates: metres from the first scan, no axis offset, equal
aspect, every decision its own style and the legend outside the axes."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from ualpr.localize.route import route_figure


def _session(mode: str = "loop-closure"):
    """Two laps of a loop in UTM coordinates: the second lap's scans match the first's."""
    t = np.linspace(0, 4 * np.pi, 80, endpoint=False)
    xy = np.c_[5_735_000.0 + 80 * np.sin(t), 620_000.0 + 120 * np.cos(t)]  # northing, easting
    hits = [SimpleNamespace(found=i >= 5, index=i - 40 if i >= 40 else i - 5,
                            accepted=i % 3 != 0) for i in range(80)]
    result = SimpleNamespace(mode=mode, hits=hits, eligible=np.arange(80),
                             recording=SimpleNamespace(name="rec", positions=lambda: xy))
    loc = SimpleNamespace(positions=xy, threshold=0.5, method=SimpleNamespace(name="standard"))
    return result, loc, xy


@pytest.mark.parametrize("mode", ["loop-closure", "localize"])
def test_route_figure_is_in_metres_from_the_first_scan_without_offset(tmp_path, kept_figures,
                                                                      mode):
    result, loc, xy = _session(mode)
    path = route_figure(tmp_path / "route.png", result, loc, radius_m=10.0)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    (fig,) = kept_figures
    ax = fig.axes[0]
    assert ax.xaxis.get_offset_text().get_text() == ""
    assert ax.yaxis.get_offset_text().get_text() == ""
    assert ax.get_aspect() == 1.0
    assert "first scan (m)" in ax.get_xlabel() and "first scan (m)" in ax.get_ylabel()
    points = np.concatenate([c.get_offsets() for c in ax.collections])
    assert np.abs(points).max() < 300  # relative, not 5.7e6
    assert (xy[:, ::-1] - xy[0, ::-1]).min(axis=0) == pytest.approx(points.min(axis=0))
    legend = ax.get_legend()
    box, axes_box = legend.get_window_extent(), ax.get_window_extent()
    assert box.x0 >= axes_box.x1  # right of the axes, over no data
    labels = [t.get_text() for t in legend.get_texts()]
    for decision in ("accepted, right", "accepted, wrong", "rejected, true match existed",
                     "rejected, no true match", "no candidate (5)"):
        assert any(label.startswith(decision) for label in labels), decision
    decisions = [c for c in ax.collections if not c.get_label().startswith("map")]
    assert len({tuple(c.get_facecolor()[0]) for c in decisions}) == len(decisions) >= 3

"""The report's figures, drawn from small inputs: one style per method, legends off the data,
the error-rejection references, one axis convention, no axis offsets, the Pareto front and
labels that do not overlap."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.colors import to_hex
from matplotlib.text import Text

from ualpr import plotstyle
from ualpr.methods import display_name
from ualpr.report import figures

METHODS = ["standard", "standard+margin", "standard+ratio", "ensemble", "ppe"]
SHOWN = [display_name(m) for m in METHODS]  # legends name methods as every table does


def _methods_lines(ax) -> list:
    return [line for line in ax.get_lines() if line.get_label() in SHOWN]


def _outside(inner, outer) -> bool:
    """No overlap at all between two display-space boxes."""
    return (inner.x0 >= outer.x1 or inner.x1 <= outer.x0
            or inner.y0 >= outer.y1 or inner.y1 <= outer.y0)


def _legend(fig):
    legends = fig.legends + [ax.get_legend() for ax in fig.axes if ax.get_legend()]
    assert len(legends) == 1
    return legends[0]


def _assert_legend_outside(fig) -> None:
    box = _legend(fig).get_window_extent()
    for ax in fig.axes:
        if ax.get_visible():
            assert _outside(box, ax.get_window_extent()), ax.get_title()


def test_identical_recall_curves_stay_visible_with_distinct_styles(tmp_path, kept_figures):
    """Three methods share Standard's Recall@K (the training-free scores): each keeps its own
    (colour, line style, marker), the later ones are thinner, and the legend is outside."""
    same = list(np.linspace(60, 90, 25))
    curves = {ts: {m: same if m.startswith("standard") else list(np.linspace(65, 95, 25))
                   for m in METHODS} for ts in ("a", "b")}
    figures.recall_curves(curves, tmp_path / "r.png")
    (fig,) = kept_figures
    ax = fig.axes[0]
    lines = _methods_lines(ax)
    assert [line.get_label() for line in lines] == SHOWN
    combos = {(to_hex(line.get_color()), str(line.get_linestyle()), line.get_marker())
              for line in lines}
    assert len(combos) == len(METHODS)
    widths = [line.get_linewidth() for line in lines]
    assert widths == sorted(widths, reverse=True) and widths[0] > widths[-1]
    assert lines[0].get_linestyle() == "-" and all(line.get_linestyle() != "-"
                                                   for line in lines[1:])
    _assert_legend_outside(fig)
    assert [t.get_text() for t in _legend(fig).get_texts()] == SHOWN


def test_a_method_keeps_its_style_across_figures(tmp_path, kept_figures):
    rng = np.random.default_rng(0)
    correct, u = rng.random(50) < 0.7, rng.random(50)
    figures.recall_curves({"a": {"ppe": [50.0, 60.0], "standard": [40.0, 50.0]}},
                          tmp_path / "r.png")
    figures.precision_recall_curves({"a": {"standard": (correct, u), "ppe": (correct, u)}},
                                    tmp_path / "pr.png")
    first, second = kept_figures

    def colours(fig):
        return {line.get_label(): (to_hex(line.get_color()), line.get_marker())
                for line in fig.axes[0].get_lines()}

    assert colours(first) == colours(second)
    assert colours(first)["PPE"] == (to_hex(plotstyle.method_style("ppe").color),
                                     plotstyle.method_style("ppe").marker)


def test_styles_differ_for_many_methods():
    combos = {(s.color, s.marker) for s in map(plotstyle.style_of_slot, range(56))}
    assert len(combos) == 56
    assert plotstyle.style_of_slot(0).linestyle == "-"
    assert all(plotstyle.style_of_slot(i).color in plotstyle.OKABE_ITO.values()
               for i in range(20))


def test_precision_recall_axes_are_both_percent(tmp_path, kept_figures):
    correct = np.array([1, 1, 0, 1, 0, 1, 1, 0], bool)
    figures.precision_recall_curves({"a": {"standard": (correct, np.arange(8.0))}},
                                    tmp_path / "pr.png")
    ax = kept_figures[0].axes[0]
    (line,) = _methods_lines(ax)
    x, y = line.get_xydata().T
    assert x.max() == pytest.approx(100.0) and y.max() == pytest.approx(100.0)
    assert ax.get_xlim() == pytest.approx((0, 100.5)) and ax.get_ylim() == pytest.approx((0, 100.5))
    assert "(%)" in ax.get_xlabel() and "(%)" in ax.get_ylabel()
    # the first accepted is correct (precision 100%) and recall ends at 100% with 5/8 precision
    assert (x[0], y[0]) == pytest.approx((20.0, 100.0))
    assert (x[-1], y[-1]) == pytest.approx((100.0, 62.5))


def test_error_rejection_has_oracle_and_random_references(tmp_path, kept_figures):
    """30% errors: the oracle is at 30% with nothing rejected and 0 from 30% rejected on;
    random rejection stays at 30%."""
    rejection = np.linspace(0, 1, 11)
    error = np.clip(30 - 25 * rejection, 0, None)
    figures.error_rejection_curves({"a": {"standard": (rejection, error),
                                          "ppe": (rejection, error)}}, tmp_path / "er.png")
    fig = kept_figures[0]
    ax = fig.axes[0]
    by_label = {line.get_label(): line for line in ax.get_lines()}
    oracle = by_label["oracle: errors rejected first"]
    random = by_label["random rejection"]
    ox, oy = oracle.get_xydata().T
    assert oy[0] == pytest.approx(30.0)
    assert np.interp(30.0, ox, oy) == pytest.approx(0.0)
    assert np.interp(15.0, ox, oy) == pytest.approx(100 * 0.15 / 0.85)
    assert (oy[ox >= 30.0] == 0).all() and (np.diff(oy) <= 1e-12).all()
    assert np.allclose(random.get_ydata(), 30.0)
    for ref in (oracle, random):
        assert ref.get_linewidth() < min(line.get_linewidth() for line in _methods_lines(ax))
        assert to_hex(ref.get_color()) == to_hex(plotstyle.REFERENCE)
    _assert_legend_outside(fig)


def test_error_rejection_references_name_their_method_when_rates_differ(tmp_path,
                                                                         kept_figures):
    r = np.linspace(0, 1, 5)
    figures.error_rejection_curves({"a": {"standard": (r, 20 - 20 * r), "ppe": (r, 40 - 40 * r)}},
                                   tmp_path / "er.png")
    labels = {line.get_label() for line in kept_figures[0].axes[0].get_lines()}
    assert {"oracle: errors rejected first (Standard)", "random rejection (Standard)"} <= labels


def test_oracle_error():
    assert figures.oracle_error(0.25, np.array([0, 0.1, 0.25, 0.5])) == pytest.approx(
        [0.25, 0.15 / 0.9, 0, 0])


def test_rejection_map_has_no_axis_offset_on_utm_coordinates(tmp_path, kept_figures):
    pos = np.c_[5_735_000.0 + np.linspace(0, 300, 40), 620_000.0 + 50 * np.sin(np.arange(40))]
    is_q = np.arange(40) >= 10
    figures.rejection_map(pos, np.arange(30) % 3 > 0, np.arange(30.0), is_q, tmp_path / "m.png")
    fig = kept_figures[0]
    ax = fig.axes[0]
    assert ax.xaxis.get_offset_text().get_text() == ""
    assert ax.yaxis.get_offset_text().get_text() == ""
    route = ax.get_lines()[0]
    assert route.get_xydata()[0] == pytest.approx([0.0, 0.0])  # metres from the first scan
    assert ax.get_ylim()[1] < 1000 and "first scan (m)" in ax.get_xlabel()
    _assert_legend_outside(fig)


def test_pareto_front_is_the_non_dominated_methods():
    pts = {"standard": (10, 70), "cheap_bad": (5, 60), "dominated": (12, 69),
           "ensemble": (50, 80), "slow_same": (60, 80), "mid": (20, 75), "nan": (1, np.nan)}
    assert figures.pareto_front(pts) == ["cheap_bad", "standard", "mid", "ensemble"]
    assert figures.pareto_front(pts, higher_is_better=False) == ["cheap_bad"]
    assert figures.pareto_front({"a": (1, 1), "b": (1, 1)}) == ["a", "b"]  # ties: both


def test_pareto_figure_draws_the_front_and_labels_do_not_overlap(tmp_path, kept_figures):
    """Nine methods, five of them almost on top of each other."""
    pts = {"standard": (10.0, 70.0), "standard+margin": (10.1, 70.2),
           "standard+ratio": (10.1, 70.1), "standard+zscore": (10.2, 70.0),
           "standard+spread": (10.0, 70.1), "ensemble": (50.0, 80.0), "ppe": (12.0, 72.0),
           "dropout": (40.0, 71.0), "packed": (15.0, 78.0)}
    figures.pareto(pts, tmp_path / "p.png", metric="mean AuROC (%)")
    fig = kept_figures[0]
    ax = fig.axes[0]
    (front,) = [line for line in ax.get_lines() if line.get_label().startswith("Pareto front")]
    assert front.get_drawstyle() == "steps-post"
    expected = figures.pareto_front(pts)
    assert expected == ["standard+spread", "standard+margin", "ppe", "packed", "ensemble"]
    assert [tuple(p) for p in front.get_xydata()] == [pts[m] for m in expected]
    shown = {display_name(m) for m in pts}
    texts = [t for t in ax.texts if t.get_text() in shown]
    assert sorted(t.get_text() for t in texts) == sorted(shown)
    boxes = [Text.get_window_extent(t) for t in texts]  # the text, not its leader line
    for i, a in enumerate(boxes):
        for b in boxes[i + 1:]:
            assert _outside(a, b)
    _assert_legend_outside(fig)


def test_spread_labels_keeps_the_gap_and_the_bounds():
    y = figures.spread_labels([0.5, 0.5, 0.51, 0.99, 0.2], gap=0.05)
    s = np.sort(y)
    assert (np.diff(s) >= 0.05 - 1e-12).all() and s.max() <= 1.0 and s.min() >= 0.0
    assert y[4] == pytest.approx(0.2)  # a label with room stays at its point


def test_forest_plot_draws_every_difference_with_its_interval_on_shared_rows(tmp_path,
                                                                             kept_figures):
    data = {metric: {"all sets": {"ppe": (1.0, -0.5, 2.5), "ensemble": (6.5, 5.4, 7.7)},
                     "novel sets": {"ppe": (0.5, -1.0, 2.0), "ensemble": (6.0, 4.0, 8.0)}}
            for metric in ("R@1", "AuROC", "AuER")}
    figures.forest(data, tmp_path / "f.png")
    fig = kept_figures[0]
    axes = [ax for ax in fig.axes if ax.get_visible()]
    assert len(axes) == 3 and axes[0].get_shared_y_axes().joined(axes[0], axes[2])
    assert [t.get_text() for t in axes[0].get_yticklabels()] == ["PPE", "Ensemble"]
    assert "lower is better" in axes[2].get_title()
    spans = {tuple(np.round(line.get_xdata(), 1)) for line in axes[0].get_lines()}
    assert {(5.4, 7.7), (-0.5, 2.5), (4.0, 8.0), (-1.0, 2.0)} <= spans  # every interval
    assert any(tuple(line.get_xdata()) == (0, 0) for line in axes[0].get_lines())  # the zero

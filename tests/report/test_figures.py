"""The report's figures, drawn from small inputs: one style per method, legends off the data,
the error-rejection references, one axis convention, no axis offsets, the Pareto front and
labels that do not overlap."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.colors import to_hex
from matplotlib.text import Text

from ualpr import plotstyle
from ualpr.evaluation.reliability import reliability_diagrams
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


def test_coinciding_curves_are_drawn_once_with_one_legend_entry_naming_them_all(
        tmp_path, kept_figures):
    """Three methods share Standard's Recall@K (the training-free scores): one curve, in
    Standard's style, whose one legend entry names all three; the others keep their own."""
    same = list(np.linspace(60, 90, 25))
    curves = {ts: {m: same if m.startswith("standard") else list(np.linspace(65, 95, 25) + i)
                   for i, m in enumerate(METHODS)} for ts in ("a", "b")}
    figures.recall_curves(curves, tmp_path / "r.png")
    (fig,) = kept_figures
    ax = fig.axes[0]
    labels = [line.get_label().replace("\n", " ") for line in ax.get_lines()]
    assert labels == ["Standard = Standard + margin = Standard + ratio", "Ensemble", "PPE"]
    (line,) = [x for x in ax.get_lines() if x.get_label().startswith("Standard")]
    assert to_hex(line.get_color()) == to_hex(plotstyle.method_style("standard").color)
    assert [t.get_text().replace("\n", " ") for t in _legend(fig).get_texts()] == labels
    _assert_legend_outside(fig)


def _panel_colours(fig) -> list[list[str]]:
    return [[to_hex(line.get_color()) for line in ax.get_lines()
             if to_hex(line.get_color()) != to_hex(plotstyle.REFERENCE)]
            for ax in fig.axes if ax.get_visible()]


def test_no_two_curves_in_a_panel_share_a_colour(tmp_path, kept_figures):
    """Sixteen methods, all different: every curve of a panel has its own colour, in each of
    the three kinds of curve figure."""
    rng = np.random.default_rng(0)
    methods = [f"method_{i}" for i in range(16)]
    recall = {"a": {m: list(np.sort(rng.uniform(0, 100, 25))) for m in methods}}
    pr = {"a": {m: (rng.random(40) < 0.7, rng.random(40)) for m in methods}}
    er = {"a": {m: (np.linspace(0, 1, 11), np.sort(rng.uniform(0, 30, 11))[::-1])
                for m in methods}}
    figures.recall_curves(recall, tmp_path / "r.png")
    figures.precision_recall_curves(pr, tmp_path / "p.png")
    figures.error_rejection_curves(er, tmp_path / "e.png")
    for fig in kept_figures:
        for colours in _panel_colours(fig):
            assert len(colours) == len(methods) and len(set(colours)) == len(colours)


def test_the_report_draws_at_most_six_methods_a_panel_the_papers_first():
    from ualpr.benchmark.report import curve_groups

    methods = ["standard", "ppe", "stun", "dropout", "ensemble", "distilled", "packed",
               "standard+spread", "standard+margin", "standard+ratio", "standard+zscore",
               "standard+learned", "scancontext", "standard+verify"]
    score = dict.fromkeys(methods, 50.0) | {"packed": 70.0, "scancontext": 60.0}
    groups = curve_groups(methods, score, "standard")
    assert groups[0] == ["standard", "ppe", "stun", "dropout", "ensemble", "packed"]
    assert all(len(g) <= plotstyle.MAX_CURVES and g[0] == "standard" for g in groups)
    drawn = [m for g in groups for m in g]
    assert sorted(set(drawn)) == sorted(methods) and len(drawn) == len(methods) + len(groups) - 1


def test_a_method_keeps_its_style_across_figures(tmp_path, kept_figures):
    rng = np.random.default_rng(0)
    correct, u = rng.random(50) < 0.7, rng.random(50)
    figures.recall_curves({"a": {"ppe": [50.0, 60.0], "standard": [40.0, 50.0]}},
                          tmp_path / "r.png")
    figures.precision_recall_curves({"a": {"standard": (correct, u), "ppe": (correct, -u)}},
                                    tmp_path / "pr.png")
    first, second = kept_figures

    def colours(fig):
        return {line.get_label(): (to_hex(line.get_color()), line.get_marker())
                for line in fig.axes[0].get_lines()}

    assert colours(first) == colours(second)
    assert colours(first)["PPE"] == (to_hex(plotstyle.method_style("ppe").color),
                                     plotstyle.method_style("ppe").marker)


def test_styles_differ_for_many_methods():
    combos = {(s.color, s.marker) for s in map(plotstyle.style_of_slot, range(144))}
    assert len(combos) == 144
    assert len({plotstyle.style_of_slot(i).color for i in range(16)}) == 16
    assert plotstyle.style_of_slot(0).linestyle == "-"
    assert all(plotstyle.style_of_slot(i).color in plotstyle.OKABE_ITO.values()
               for i in range(7))  # the first seven: Okabe-Ito, colour-blind safe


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
                                          "ppe": (rejection, np.r_[error[:1], error[1:] * 0.9])}},
                                   tmp_path / "er.png")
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


def test_precision_map_accepts_what_a_threshold_keeps_at_each_target(tmp_path, kept_figures):
    pos = np.c_[5_735_000.0 + np.linspace(0, 300, 40), 620_000.0 + 50 * np.sin(np.arange(40))]
    is_q = np.arange(40) >= 10
    # 30 queries, U rising: the 22 most certain hold one error (95%), then errors follow
    correct = np.ones(30, bool)
    correct[[5, 22, 25, 28]] = False
    u = np.arange(30.0)
    assert figures.accepted_at_precision(correct, u, 95.0).sum() == 22  # 21 / 22 right
    assert figures.accepted_at_precision(correct, u, 99.0).sum() == 5
    assert not figures.accepted_at_precision(~correct, u, 99.0).any()
    figures.precision_map(pos, correct, u, is_q, np.ones(30, bool), tmp_path / "m.png")
    fig = kept_figures[0]
    first, second = [ax for ax in fig.axes if ax.get_visible()]
    assert first.get_title().startswith("precision ≥ 95%: recall 70%")  # 21 of 30 matches
    assert second.get_title().startswith("precision ≥ 99%: recall 17%")  # 5 of 30
    assert first.xaxis.get_offset_text().get_text() == ""
    assert first.yaxis.get_offset_text().get_text() == ""
    route = first.get_lines()[0]
    assert route.get_xydata()[0] == pytest.approx([0.0, 0.0])  # metres from the first scan
    assert first.get_ylim()[1] < 1000 and "first scan (m)" in first.get_xlabel()
    _assert_legend_outside(fig)


def _smallest_text_at_800_px(fig, png) -> float:
    """The smallest text of a saved figure in points, the PNG shown 800 CSS px (96/in) wide."""
    from matplotlib.image import imread

    width_in = imread(png).shape[1] / 120  # the report saves at 120 dpi
    sizes = [t.get_fontsize() for t in fig.findobj(Text) if t.get_visible() and t.get_text()]
    return min(sizes) * min(1.0, 800 / (96 * width_in))


def test_no_text_under_8_pt_on_a_page_800_px_wide(tmp_path, kept_figures):
    rng = np.random.default_rng(0)
    sets = [f"set_{i}" for i in range(7)]
    methods = ["standard", "ppe", "stun", "dropout", "ensemble", "distilled"]
    pngs = [
        figures.recall_curves({ts: {m: list(np.sort(rng.uniform(0, 100, 25))) for m in methods}
                               for ts in sets}, tmp_path / "r.png"),
        figures.precision_recall_curves({ts: {m: (rng.random(40) < 0.7, rng.random(40))
                                              for m in methods} for ts in sets},
                                        tmp_path / "p.png"),
        figures.error_rejection_curves({ts: {m: (np.linspace(0, 1, 11), np.linspace(30, 0, 11))
                                             for m in methods} for ts in sets},
                                       tmp_path / "e.png"),
        figures.forest({k: {"all sets": {m: (1.0, 0.0, 2.0) for m in methods}}
                        for k in ("R@1", "AuER")}, tmp_path / "f.png"),
        figures.pareto({m: (10.0 + i, 70.0 + i) for i, m in enumerate(methods)},
                       tmp_path / "pa.png"),
        figures.ensemble_size_ablation({"R@1": {ts: [1.0, 2.0] for ts in sets},
                                        "AuROC": {ts: [0.5, 1.0] for ts in sets}},
                                       [2, 3], tmp_path / "a.png"),
        reliability_diagrams({ts: {"standard+learned": (rng.random(60) < 0.7, rng.random(60))}
                              for ts in sets}, tmp_path / "rel.png"),
        figures.precision_map(np.c_[np.arange(20.0), np.zeros(20)], np.arange(10) % 3 > 0,
                              np.arange(10.0), np.arange(20) >= 10, np.ones(10, bool),
                              tmp_path / "m.png"),
    ]
    for fig, png in zip(kept_figures, pngs, strict=True):
        assert _smallest_text_at_800_px(fig, png) >= 8.0 - 1e-9, png.name


def test_compared_panels_share_their_y_axis(tmp_path, kept_figures):
    data = {ts: {"standard": (np.linspace(0, 1, 11), np.linspace(k, 0, 11))}
            for k, ts in ((30, "a"), (60, "b"))}
    figures.error_rejection_curves(data, tmp_path / "e.png")
    a, b = [ax for ax in kept_figures[0].axes if ax.get_visible()]
    assert a.get_ylim() == b.get_ylim() and a.get_ylim()[1] >= 60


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

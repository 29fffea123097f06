"""The report's figures (PNG). Each function takes plain arrays and writes one file.

matplotlib runs on the Agg backend so figures render on machines without a screen. The look
comes from `ualpr.plotstyle`, shared with the route figure and the world previews: a method
keeps its colour and marker in every figure, no two methods in a panel share a colour, legends
sit outside the axes, and text stays legible on a page 800 px wide. Curves that coincide (the
training-free scores share Standard's network, hence its Recall@K) are drawn once, with one
legend entry naming them all; panels that are compared share their y-axis.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ualpr import plotstyle  # noqa: E402
from ualpr.fileio import atomic_path  # noqa: E402
from ualpr.methods import display_name  # noqa: E402

F = TypeVar("F", bound=Callable[..., Any])


def _readable(draw: F) -> F:
    """Draw with the report's text sizes (`plotstyle.TEXT`)."""
    @functools.wraps(draw)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        with matplotlib.rc_context(plotstyle.TEXT):
            return draw(*args, **kwargs)

    return wrapper  # type: ignore[return-value]


def _save(fig: plt.Figure, path: Path) -> Path:
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def _grid(n: int, height: float = 2.9, sharey: bool = False,
          ) -> tuple[plt.Figure, list[plt.Axes]]:
    """Up to three panels a row, the whole at most `plotstyle.MAX_WIDTH_IN` wide (with room for
    the y labels that `bbox_inches="tight"` adds)."""
    cols = min(n, 3)
    rows = (n + cols - 1) // cols
    width = min(4.2, (plotstyle.MAX_WIDTH_IN - 0.6) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(width * cols, height * rows), squeeze=False,
                             sharey=sharey)
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    if sharey:
        for ax in axes.flat[:n]:
            ax.yaxis.set_tick_params(labelleft=True)  # each panel reads on its own
    return fig, list(axes.flat)  # a list: the legend walks the panels again after drawing


def _finish_grid(fig: plt.Figure, axes: Sequence[plt.Axes], title: str) -> None:
    """The suptitle and one legend for every panel, under the figure."""
    fig.suptitle(title)
    fig.tight_layout()
    plotstyle.figure_legend(fig, axes)


def coinciding(curves: Mapping[str, tuple[np.ndarray, np.ndarray]],
               ) -> list[tuple[list[str], np.ndarray, np.ndarray]]:
    """The curves `(x, y)` by method, those that coincide point for point gathered: a list of
    (methods, x, y), in the order of each group's first method."""
    groups: list[tuple[list[str], np.ndarray, np.ndarray]] = []
    for method, (x, y) in curves.items():
        x, y = np.asarray(x, float), np.asarray(y, float)
        for methods, gx, gy in groups:
            if gx.shape == x.shape and gy.shape == y.shape and np.allclose(
                    gx, x, equal_nan=True) and np.allclose(gy, y, equal_nan=True):
                methods.append(method)
                break
        else:
            groups.append(([method], x, y))
    return groups


def _label(methods: Sequence[str], width: int = 40) -> str:
    """One legend entry for curves that coincide, "Standard = Standard + spread = ...", broken
    into lines between names."""
    lines = [display_name(methods[0])]
    for name in map(display_name, methods[1:]):
        if len(lines[-1]) + len(name) + 3 > width:
            lines[-1] += " ="
            lines.append(name)
        else:
            lines[-1] += f" = {name}"
    return "\n".join(lines)


def _draw_curves(ax: plt.Axes, curves: Mapping[str, tuple[np.ndarray, np.ndarray]],
                 marks: Callable[[int, int], Any] | None = None) -> None:
    """Each group of coinciding curves once, in its first method's style, labelled with all
    of them; `marks(rank, n)`: where on the curve its markers go (`markevery`)."""
    for rank, (methods, x, y) in enumerate(coinciding(curves)):
        every = marks(rank, len(x)) if marks is not None and len(x) else None
        ax.plot(x, y, label=_label(methods), markevery=every,
                **plotstyle.method_style(methods[0]).curve())


@_readable
def recall_curves(curves: Mapping[str, Mapping[str, Sequence[float]]], path: Path,
                  title: str = "Recall@K") -> Path:
    """`curves[test_set][method]` = Recall@1..K in percent; one panel per set, y shared."""
    fig, axes = _grid(len(curves), sharey=True)
    for ax, (test_set, by_method) in zip(axes, curves.items()):
        _draw_curves(ax, {m: (np.arange(1, len(v) + 1), np.asarray(v, float))
                          for m, v in by_method.items()},
                     lambda rank, n: (rank % 4, 4) if n > 12 else None)
        ax.set(title=test_set, xlabel="K (candidates)", ylabel="Recall@K (%)", ylim=(0, 100.5))
        ax.grid(alpha=0.3)
    _finish_grid(fig, axes, title)
    return _save(fig, path)


def _accepted_curve(correct: np.ndarray, uncertainty: np.ndarray,
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Accepting the least uncertain first: (recall of the correct, precision) in %."""
    order = np.argsort(uncertainty, kind="stable")
    hits = np.cumsum(np.asarray(correct, bool)[order])
    total = max(int(hits[-1]) if len(hits) else 0, 1)
    return 100 * hits / total, 100 * hits / np.arange(1, len(hits) + 1)


@_readable
def precision_recall_curves(
    data: Mapping[str, Mapping[str, tuple[np.ndarray, np.ndarray]]], path: Path,
    title: str = "Precision-recall of accepted predictions",
) -> Path:
    """`data[test_set][method]` = (correct, uncertainty). Accepting the least uncertain first:
    recall = accepted correct / all correct, precision = correct among accepted; both in %."""
    fig, axes = _grid(len(data), sharey=True)
    for ax, (test_set, by_method) in zip(axes, data.items()):
        _draw_curves(ax, {m: _accepted_curve(c, u) for m, (c, u) in by_method.items()},
                     lambda rank, n: [min(n // 2 + rank * n // 50, n - 1)])
        ax.set(title=test_set, xlabel="recall of correct predictions (%)",
               ylabel="precision (%)", xlim=(0, 100.5), ylim=(0, 100.5))
        ax.grid(alpha=0.3)
    _finish_grid(fig, axes, title)
    return _save(fig, path)


def oracle_error(error_rate: float, rejection: np.ndarray) -> np.ndarray:
    """Error among kept when the errors are rejected first, the best any uncertainty can do;
    both fractions of 1. Rejecting r keeps (e - r) errors among (1 - r) until r = e, then none."""
    r = np.asarray(rejection, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(r < error_rate, (error_rate - r) / (1 - r), 0.0)


@_readable
def error_rejection_curves(
    data: Mapping[str, Mapping[str, tuple[np.ndarray, np.ndarray]]], path: Path,
    title: str = "Error vs rejection",
) -> Path:
    """`data[test_set][method]` = (rejection fractions, error rates in percent).

    Each panel has two references in thin grey: the oracle (the errors rejected first, zero
    error once the rejected share reaches the error rate) and random rejection (the error rate,
    flat). They come from the first method's error at no rejection; when the methods' error
    rates differ (different networks) the labels say whose. The panels share their y-axis."""
    fig, axes = _grid(len(data), sharey=True)
    grid = np.linspace(0, 1, 201)
    for ax, (test_set, by_method) in zip(axes, data.items()):
        curves = {m: (100 * np.asarray(r, float), np.asarray(e, float))
                  for m, (r, e) in by_method.items()}
        _draw_curves(ax, curves, lambda rank, size, n=len(curves) + 1: [size * (rank + 1) // n])
        rates = [(m, float(e[0])) for m, (_, e) in curves.items()
                 if len(e) and np.isfinite(e[0])]
        if rates:
            method, rate = rates[0]
            whose = ("" if np.allclose([r for _, r in rates], rate)
                     else f" ({display_name(method)})")
            r = np.union1d(grid, [rate / 100])
            ref = {"color": plotstyle.REFERENCE, "linewidth": 0.8, "zorder": 1}
            ax.plot(100 * r, 100 * oracle_error(rate / 100, r), linestyle=":",
                    label=f"oracle: errors rejected first{whose}", **ref)
            ax.plot([0, 100], [rate, rate], linestyle="--",
                    label=f"random rejection{whose}", **ref)
        ax.set(title=test_set, xlabel="rejected (%)", ylabel="error among kept (%)",
               xlim=(0, 100))
        ax.grid(alpha=0.3)
    axes[0].set_ylim(bottom=0)  # after every panel: the shared top fits them all
    _finish_grid(fig, axes, title)
    return _save(fig, path)


@_readable
def ensemble_size_ablation(
    gains: Mapping[str, Mapping[str, Sequence[float]]], sizes: Sequence[int], path: Path,
    title: str = "Ensemble size: gain over Standard",
) -> Path:
    """`gains[metric][test_set]` = gain over Standard for each ensemble size in `sizes`."""
    fig, axes = _grid(len(gains))
    styles = plotstyle.category_styles(ts for by_set in gains.values() for ts in by_set)
    for ax, (metric, by_set) in zip(axes, gains.items()):
        for test_set, values in by_set.items():
            ax.plot(sizes, values, label=test_set, **styles[test_set].curve())
        ax.axhline(0, color=plotstyle.REFERENCE, lw=0.8)
        ax.set(title=metric, xlabel="ensemble members M", ylabel=f"Δ {metric} (points)")
        ax.set_xticks(list(sizes))
        ax.grid(alpha=0.3)
    _finish_grid(fig, axes, title)
    return _save(fig, path)


def accepted_at_precision(correct: np.ndarray, uncertainty: np.ndarray,
                          target: float) -> np.ndarray:
    """Which queries a threshold on U accepts (ties together) when it accepts as many as it can
    while at least `target`% of the accepted are correct; none when even the most certain
    fall short."""
    correct, u = np.asarray(correct, bool), np.asarray(uncertainty, float)
    values = np.unique(u)
    accepted = np.zeros(len(u), bool)
    for value in values:  # thresholds from the most certain up; keep the largest that holds
        mask = u <= value
        if 100 * correct[mask].mean() >= target - 1e-9:
            accepted = mask
    return accepted


@_readable
def precision_map(
    positions: np.ndarray, correct: np.ndarray, uncertainty: np.ndarray,
    is_query: np.ndarray, has_true_match: np.ndarray, path: Path,
    targets: Sequence[float] = (95.0, 99.0), title: str = "In-session route",
) -> Path:
    """The route, one panel per target precision: the queries a threshold on U accepts while
    at least that share of them is right (correct / wrong accepted) and the rest rejected,
    with the recall (accepted correct over queries with a true match) it leaves.

    positions (N, 2) northing/easting of every scan; the other arrays cover the queries only,
    in the order of `np.flatnonzero(is_query)`. Plotted in metres from the first scan, as the
    deployment's route figure is: UTM northings (5.7e6 m) would need a '+5.735e6' axis offset.
    """
    q = np.flatnonzero(is_query)
    correct = np.asarray(correct, bool)
    matches = max(int(np.asarray(has_true_match, bool).sum()), 1)
    positions = np.asarray(positions, float)
    rel = positions - (positions[0] if len(positions) else 0.0)
    fig, axes = plt.subplots(1, len(targets), figsize=(3.9 * len(targets), 4.4), squeeze=False,
                             sharex=True, sharey=True)
    for ax, target in zip(axes.flat, targets):
        accepted = accepted_at_precision(correct, uncertainty, target)
        ax.plot(rel[:, 1], rel[:, 0], color=plotstyle.REFERENCE, lw=1, zorder=1, label="route")
        groups = (
            ("correct, accepted", accepted & correct, plotstyle.OUTCOME["right"], "o", 10),
            ("wrong, accepted", accepted & ~correct, plotstyle.OUTCOME["wrong"], "X", 30),
            ("rejected", ~accepted, plotstyle.OUTCOME["rejected"], ".", 8),
        )
        for label, mask, color, marker, size in groups:
            pts = rel[q[mask]]
            ax.scatter(pts[:, 1], pts[:, 0], s=size, color=color, marker=marker,
                       label=label, zorder=2)
        recall = 100 * int((accepted & correct).sum()) / matches
        ax.set(title=f"precision ≥ {target:g}%: recall {recall:.0f}%\n"
                     f"({int(accepted.sum())} accepted, {int((accepted & ~correct).sum())} "
                     "wrong)", xlabel="east of the first scan (m)", aspect="equal")
        plotstyle.plain_axes(ax)
    axes.flat[0].set_ylabel("north of the first scan (m)")
    fig.suptitle(title)
    fig.tight_layout()
    plotstyle.figure_legend(fig, list(axes.flat))
    return _save(fig, path)


@_readable
def architecture_ablation(
    gains: Mapping[str, Mapping[str, Mapping[str, float]]], path: Path,
    title: str = "Ensembles minus Standard, per network",
) -> Path:
    """The paper's Figure 4. `gains[metric][network][test_set]` = Ensembles minus Standard."""
    fig, axes = _grid(len(gains))
    styles = plotstyle.category_styles(n for by_network in gains.values() for n in by_network)
    hatches = ("", "//", "..", "xx", "\\\\", "oo", "--")
    for ax, (metric, by_network) in zip(axes, gains.items()):
        networks = list(by_network)
        test_sets = list(dict.fromkeys(ts for v in by_network.values() for ts in v))
        width = 0.8 / max(len(networks), 1)
        x = np.arange(len(test_sets))
        for i, network in enumerate(networks):
            values = [by_network[network].get(ts, np.nan) for ts in test_sets]
            ax.bar(x + (i - (len(networks) - 1) / 2) * width, values, width, label=network,
                   color=styles[network].color, hatch=hatches[i % len(hatches)],
                   edgecolor="white", linewidth=0.5)
        ax.axhline(0, color="k", lw=0.8)
        ax.set_xticks(x, test_sets, rotation=30, ha="right")
        ax.set(title=metric, ylabel=f"Δ {metric} (points)")
        ax.grid(alpha=0.3, axis="y")
    _finish_grid(fig, axes, title)
    return _save(fig, path)


def pareto_front(points: Mapping[str, tuple[float, float]],
                 higher_is_better: bool = True) -> list[str]:
    """The non-dominated methods, cheapest first: no other method is at most as costly and at
    least as good with one of the two strictly. Non-finite points are left out."""
    sign = 1.0 if higher_is_better else -1.0
    pts = {m: (float(c), sign * float(v)) for m, (c, v) in points.items()
           if np.isfinite(c) and np.isfinite(v)}
    front = [m for m, (c, v) in pts.items()
             if not any(c2 <= c and v2 >= v and (c2 < c or v2 > v) for c2, v2 in pts.values())]
    return sorted(front, key=lambda m: (pts[m][0], -pts[m][1]))


def spread_labels(y: Sequence[float], gap: float, low: float = 0.0,
                  high: float = 1.0) -> np.ndarray:
    """Label heights near `y` at least `gap` apart and within [low, high] (where they fit):
    sorted by y, each pushed up past the one below, then the stack pushed down from the top."""
    y = np.asarray(y, float)
    order = np.argsort(y, kind="stable")
    out = np.empty_like(y)
    prev = -np.inf
    for i in order:
        out[i] = max(y[i], prev + gap, low)
        prev = out[i]
    ceiling = high
    for i in order[::-1]:
        out[i] = min(out[i], ceiling)
        ceiling = out[i] - gap
    return out


@_readable
def pareto(points: Mapping[str, tuple[float, float]], path: Path, metric: str = "AuROC",
           title: str = "Uncertainty quality vs cost", higher_is_better: bool = True) -> Path:
    """`points[method]` = (ms per query, metric). The Pareto front (the methods no other beats
    at no more cost) is a step line; labels are stacked so they never overlap, each joined to
    its point by a thin leader line."""
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    shown = {m: (float(c), float(v)) for m, (c, v) in points.items()
             if np.isfinite(c) and np.isfinite(v)}
    for method, (ms, value) in shown.items():
        style = plotstyle.method_style(method)
        ax.scatter([ms], [value], color=style.color, marker=style.marker, s=40, zorder=3)
    front = pareto_front(shown, higher_is_better)
    if front:
        ax.plot([shown[m][0] for m in front], [shown[m][1] for m in front],
                drawstyle="steps-post", color=plotstyle.REFERENCE, lw=1.2, zorder=2,
                label=f"Pareto front ({'higher' if higher_is_better else 'lower'} is better, "
                      "at no more cost)")
    ax.set(title=title, xlabel="ms per query (batch 1)", ylabel=metric)
    ax.grid(alpha=0.3)
    if shown:
        xs = np.array([c for c, _ in shown.values()])
        ys = np.array([v for _, v in shown.values()])
        xspan = max(np.ptp(xs), 1e-9 + abs(xs.max()) * 0.1)
        yspan = max(np.ptp(ys), 1e-9 + abs(ys.max()) * 0.1)
        # room on the right for the labels, and above / below for the stack
        ax.set_xlim(xs.min() - 0.05 * xspan, xs.max() + 0.45 * xspan)
        ax.set_ylim(ys.min() - 0.1 * yspan, ys.max() + 0.1 * yspan)
    if front:
        plotstyle.legend_right(ax, loc="upper center", bbox_to_anchor=(0.5, -0.15))
    if shown:
        fig.tight_layout()  # the final size of the axes, which the label spacing depends on
        _place_labels(fig, ax, shown)
    return _save(fig, path)


def _place_labels(fig: plt.Figure, ax: plt.Axes,
                  shown: Mapping[str, tuple[float, float]]) -> None:
    """Each method's name right of its point, at heights `spread_labels` keeps one line apart."""
    to_axes = ax.transData + ax.transAxes.inverted()
    pos = to_axes.transform(np.array(list(shown.values())))
    height_pt = ax.get_window_extent().height * 72 / fig.dpi
    gap = 1.5 * plotstyle.MIN_TEXT_PT / max(height_pt, 1.0)  # one line and a little air
    y = spread_labels(pos[:, 1], gap, low=gap / 2, high=1 - gap / 2)
    for (method, (ms, value)), (x, _), yl in zip(shown.items(), pos, y):
        moved = abs(yl - to_axes.transform([(ms, value)])[0, 1]) > gap / 4
        ax.annotate(display_name(method), (ms, value), xytext=(x + 0.025, yl),
                    textcoords="axes fraction", va="center", ha="left",
                    annotation_clip=False,
                    arrowprops={"arrowstyle": "-", "color": "0.5", "lw": 0.5,
                                "shrinkA": 0, "shrinkB": 3} if moved else None)


@_readable
def forest(data: Mapping[str, Mapping[str, Mapping[str, tuple[float, float, float]]]],
           path: Path, reference: str = "Standard", title: str = "Difference to Standard",
           lower_is_better: Sequence[str] = ("AuER",)) -> Path:
    """`data[metric][group][method]` = (difference to `reference`, paired interval lo, hi), in
    points; groups are "all sets" (filled) and "novel sets" (hollow, just below). One panel
    per metric, the methods down a shared y-axis, a line at 0: an interval that does not cross
    it is a difference this benchmark can tell from noise."""
    metrics = list(data)
    methods = list(dict.fromkeys(m for by_group in data.values() for by_method in
                                 by_group.values() for m in by_method))
    groups = list(dict.fromkeys(g for by_group in data.values() for g in by_group))
    fig, axes = plt.subplots(1, len(metrics), sharey=True, squeeze=False,
                             figsize=(7.2, 2.1 + 0.32 * max(len(methods), 1)))
    axes = list(axes.flat)
    for ax, metric in zip(axes, metrics):
        for g, group in enumerate(groups):
            for y, method in enumerate(methods):
                if method not in data[metric].get(group, {}):
                    continue
                value, lo, hi = data[metric][group][method]
                color = plotstyle.method_style(method).color
                yy = y + 0.28 * g
                if np.isfinite(lo) and np.isfinite(hi):
                    ax.plot([lo, hi], [yy, yy], color=color, linewidth=1.6, zorder=2)
                ax.plot([value], [yy], marker="o" if g == 0 else "D", markersize=5,
                        color=color, markerfacecolor=color if g == 0 else "white",
                        linestyle="none", zorder=3)
        ax.axvline(0, color=plotstyle.REFERENCE, linewidth=0.8, zorder=1)
        better = "lower" if metric in lower_is_better else "higher"
        ax.set_title(f"Δ{metric}\n({better} is better)")
        ax.set_xlabel("points")
        ax.grid(alpha=0.3, axis="x")
    axes[0].set_yticks(range(len(methods)), [display_name(m) for m in methods])
    axes[0].set_ylim(len(methods) - 0.4, -0.6)
    fig.suptitle(f"{title}:\nmean over the test sets, 95% paired intervals")
    handles = [plt.Line2D([], [], marker="o" if g == 0 else "D", color="0.2",
                          markerfacecolor="0.2" if g == 0 else "white", linestyle="none",
                          label=group) for g, group in enumerate(groups)]
    fig.legend(handles=handles, loc="lower center", ncol=len(groups), frameon=False,
               bbox_to_anchor=(0.5, -0.02))
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path

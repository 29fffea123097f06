"""The report's figures (PNG). Each function takes plain arrays and writes one file.

matplotlib runs on the Agg backend so figures render on machines without a screen. The look
(Okabe-Ito colours, one style per method in every figure, legends outside the axes) comes from
`ualpr.plotstyle`, shared with the route figure and the world previews.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ualpr import plotstyle  # noqa: E402
from ualpr.fileio import atomic_path  # noqa: E402
from ualpr.methods import display_name  # noqa: E402


def _save(fig: plt.Figure, path: Path) -> Path:
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def _grid(n: int, width: float = 4.0, height: float = 3.2) -> tuple[plt.Figure, list[plt.Axes]]:
    cols = min(n, 3)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(width * cols, height * rows), squeeze=False)
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    return fig, list(axes.flat)  # a list: the legend walks the panels again after drawing


def _finish_grid(fig: plt.Figure, axes: Sequence[plt.Axes], title: str) -> None:
    """The suptitle and one legend for every panel, to the right of the figure."""
    fig.suptitle(title)
    plotstyle.figure_legend(fig, axes)


def recall_curves(curves: Mapping[str, Mapping[str, Sequence[float]]], path: Path,
                  title: str = "Recall@K") -> Path:
    """`curves[test_set][method]` = Recall@1..K in percent.

    Methods often tie (the training-free scores share Standard's network, so their Recall@K is
    Standard's): each later curve is thinner and dashed, with hollow markers at other K, so a
    tie shows as one line with several styles on it rather than the last method alone."""
    fig, axes = _grid(len(curves))
    for ax, (test_set, by_method) in zip(axes, curves.items()):
        for rank, (method, values) in enumerate(by_method.items()):
            k = np.arange(1, len(values) + 1)
            every = (rank % 4, 4) if len(values) > 12 else None
            ax.plot(k, values, label=display_name(method), markevery=every,
                    **plotstyle.method_style(method).line(rank))
        ax.set(title=test_set, xlabel="K (candidates)", ylabel="Recall@K (%)", ylim=(0, 100.5))
        ax.grid(alpha=0.3)
    _finish_grid(fig, axes, title)
    return _save(fig, path)


def precision_recall_curves(
    data: Mapping[str, Mapping[str, tuple[np.ndarray, np.ndarray]]], path: Path,
    title: str = "Precision-recall of accepted predictions",
) -> Path:
    """`data[test_set][method]` = (correct, uncertainty). Accepting the least uncertain first:
    recall = accepted correct / all correct, precision = correct among accepted; both in %."""
    fig, axes = _grid(len(data))
    for ax, (test_set, by_method) in zip(axes, data.items()):
        for rank, (method, (correct, uncertainty)) in enumerate(by_method.items()):
            order = np.argsort(uncertainty, kind="stable")
            hits = np.cumsum(np.asarray(correct, bool)[order])
            total = max(int(hits[-1]) if len(hits) else 0, 1)
            precision = hits / np.arange(1, len(hits) + 1)
            style = plotstyle.method_style(method).line(rank)
            ax.plot(100 * hits / total, 100 * precision, label=display_name(method),
                    markevery=[min(len(hits) // 2 + rank * len(hits) // 50, len(hits) - 1)]
                    if len(hits) else None,
                    **style)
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


def error_rejection_curves(
    data: Mapping[str, Mapping[str, tuple[np.ndarray, np.ndarray]]], path: Path,
    title: str = "Error vs rejection",
) -> Path:
    """`data[test_set][method]` = (rejection fractions, error rates in percent).

    Each panel has two references in thin grey: the oracle (the errors rejected first, zero
    error once the rejected share reaches the error rate) and random rejection (the error rate,
    flat). They come from the first method's error at no rejection; when the methods' error
    rates differ (different networks) the labels say whose."""
    fig, axes = _grid(len(data))
    grid = np.linspace(0, 1, 201)
    for ax, (test_set, by_method) in zip(axes, data.items()):
        first: tuple[str, float] | None = None
        rates = []
        for rank, (method, (rejection, error)) in enumerate(by_method.items()):
            rejection, error = np.asarray(rejection, float), np.asarray(error, float)
            ax.plot(100 * rejection, error, label=display_name(method),
                    markevery=[(len(error) * (rank + 1)) // (len(by_method) + 1)]
                    if len(error) else None,
                    **plotstyle.method_style(method).line(rank))
            if len(error) and np.isfinite(error[0]):
                rates.append(float(error[0]))
                first = first or (method, float(error[0]))
        if first is not None:
            method, rate = first
            whose = "" if np.allclose(rates, rate) else f" ({display_name(method)})"
            r = np.union1d(grid, [rate / 100])
            ref = {"color": plotstyle.REFERENCE, "linewidth": 0.8, "zorder": 1}
            ax.plot(100 * r, 100 * oracle_error(rate / 100, r), linestyle=":",
                    label=f"oracle: errors rejected first{whose}", **ref)
            ax.plot([0, 100], [rate, rate], linestyle="--",
                    label=f"random rejection{whose}", **ref)
        ax.set(title=test_set, xlabel="rejected (%)", ylabel="error among kept (%)",
               xlim=(0, 100))
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    _finish_grid(fig, axes, title)
    return _save(fig, path)


def ensemble_size_ablation(
    gains: Mapping[str, Mapping[str, Sequence[float]]], sizes: Sequence[int], path: Path,
    title: str = "Ensemble size: gain over Standard",
) -> Path:
    """`gains[metric][test_set]` = gain over Standard for each ensemble size in `sizes`."""
    fig, axes = _grid(len(gains), width=5.0)
    styles = plotstyle.category_styles(ts for by_set in gains.values() for ts in by_set)
    for ax, (metric, by_set) in zip(axes, gains.items()):
        for rank, (test_set, values) in enumerate(by_set.items()):
            ax.plot(sizes, values, label=test_set, **styles[test_set].line(rank))
        ax.axhline(0, color=plotstyle.REFERENCE, lw=0.8)
        ax.set(title=metric, xlabel="ensemble members M", ylabel=f"Δ {metric} (points)")
        ax.set_xticks(list(sizes))
        ax.grid(alpha=0.3)
    _finish_grid(fig, axes, title)
    return _save(fig, path)


def rejection_map(
    positions: np.ndarray, correct: np.ndarray, uncertainty: np.ndarray,
    is_query: np.ndarray, path: Path, reject_fraction: float = 0.5,
    title: str = "In-session route",
) -> Path:
    """The route coloured by outcome when the most uncertain `reject_fraction` is rejected.

    positions (N, 2) northing/easting of every scan; the other arrays cover the queries only,
    in the order of `np.flatnonzero(is_query)`. Plotted in metres from the first scan, as the
    deployment's route figure is: UTM northings (5.7e6 m) would need a '+5.735e6' axis offset.
    """
    q = np.flatnonzero(is_query)
    n_reject = int(round(reject_fraction * len(q)))
    order = np.argsort(-np.asarray(uncertainty), kind="stable")
    rejected = np.zeros(len(q), bool)
    rejected[order[:n_reject]] = True
    correct = np.asarray(correct, bool)
    positions = np.asarray(positions, float)
    rel = positions - (positions[0] if len(positions) else 0.0)
    fig, ax = plt.subplots(figsize=(6, 6))
    ax.plot(rel[:, 1], rel[:, 0], color=plotstyle.REFERENCE, lw=1, zorder=1, label="route")
    groups = (
        ("correct", ~rejected & correct, plotstyle.OUTCOME["right"], "o", 10),
        ("incorrect (accepted)", ~rejected & ~correct, plotstyle.OUTCOME["wrong"], "X", 30),
        ("rejected", rejected, plotstyle.OUTCOME["rejected"], ".", 8),
    )
    for label, mask, color, marker, size in groups:
        pts = rel[q[mask]]
        ax.scatter(pts[:, 1], pts[:, 0], s=size, color=color, marker=marker,
                   label=f"{label} ({mask.sum()})", zorder=2)
    ax.set(title=f"{title}: {int(100 * reject_fraction)}% most uncertain rejected",
           xlabel="east of the first scan (m)", ylabel="north of the first scan (m)",
           aspect="equal")
    plotstyle.plain_axes(ax)
    plotstyle.legend_right(ax)
    return _save(fig, path)


def architecture_ablation(
    gains: Mapping[str, Mapping[str, Mapping[str, float]]], path: Path,
    title: str = "Ensembles minus Standard, per network",
) -> Path:
    """The paper's Figure 4. `gains[metric][network][test_set]` = Ensembles minus Standard."""
    fig, axes = _grid(len(gains), width=6.0)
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
    gap = 1.5 * 8 / max(height_pt, 1.0)  # one 8-point line and a little air
    y = spread_labels(pos[:, 1], gap, low=gap / 2, high=1 - gap / 2)
    for (method, (ms, value)), (x, _), yl in zip(shown.items(), pos, y):
        moved = abs(yl - to_axes.transform([(ms, value)])[0, 1]) > gap / 4
        ax.annotate(display_name(method), (ms, value), xytext=(x + 0.025, yl),
                    textcoords="axes fraction", fontsize=8, va="center", ha="left",
                    annotation_clip=False,
                    arrowprops={"arrowstyle": "-", "color": "0.5", "lw": 0.5,
                                "shrinkA": 0, "shrinkB": 3} if moved else None)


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
                             figsize=(8.0, 1.2 + 0.3 * max(len(methods), 1)))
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
        ax.set_title(f"Δ{metric} ({better} is better)", fontsize=9)
        ax.set_xlabel("points", fontsize=9)
        ax.tick_params(labelsize=8)
        ax.grid(alpha=0.3, axis="x")
    axes[0].set_yticks(range(len(methods)), [display_name(m) for m in methods])
    axes[0].set_ylim(len(methods) - 0.4, -0.6)
    fig.suptitle(f"{title}: mean over the test sets, 95% paired intervals", fontsize=10)
    handles = [plt.Line2D([], [], marker="o" if g == 0 else "D", color="0.2",
                          markerfacecolor="0.2" if g == 0 else "white", linestyle="none",
                          label=group) for g, group in enumerate(groups)]
    fig.legend(handles=handles, loc="lower center", ncol=len(groups), fontsize=8,
               frameon=False, bbox_to_anchor=(0.5, -0.02))
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path

"""The report's figures (PNG). Each function takes plain arrays and writes one file.

matplotlib runs on the Agg backend so figures render on machines without a screen.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ualpr.fileio import atomic_path  # noqa: E402


def _save(fig: plt.Figure, path: Path) -> Path:
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def _grid(n: int, width: float = 4.0, height: float = 3.2) -> tuple[plt.Figure, np.ndarray]:
    cols = min(n, 3)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(width * cols, height * rows), squeeze=False)
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    return fig, axes.flat


def recall_curves(curves: Mapping[str, Mapping[str, Sequence[float]]], path: Path,
                  title: str = "Recall@K") -> Path:
    """`curves[test_set][method]` = Recall@1..K in percent."""
    fig, axes = _grid(len(curves))
    for ax, (test_set, by_method) in zip(axes, curves.items()):
        for method, values in by_method.items():
            ax.plot(np.arange(1, len(values) + 1), values, marker=".", label=method)
        ax.set(title=test_set, xlabel="K", ylabel="Recall@K (%)", ylim=(0, 100.5))
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize="small")
    fig.suptitle(title)
    return _save(fig, path)


def precision_recall_curves(
    data: Mapping[str, Mapping[str, tuple[np.ndarray, np.ndarray]]], path: Path,
    title: str = "Precision-recall of accepted predictions",
) -> Path:
    """`data[test_set][method]` = (correct, uncertainty). Accepting the least uncertain first:
    recall = accepted correct / all correct, precision = correct among accepted."""
    fig, axes = _grid(len(data))
    for ax, (test_set, by_method) in zip(axes, data.items()):
        for method, (correct, uncertainty) in by_method.items():
            order = np.argsort(uncertainty, kind="stable")
            hits = np.cumsum(np.asarray(correct, bool)[order])
            total = max(int(hits[-1]) if len(hits) else 0, 1)
            precision = hits / np.arange(1, len(hits) + 1)
            ax.plot(hits / total, 100 * precision, label=method)
        ax.set(title=test_set, xlabel="recall of correct predictions", ylabel="precision (%)",
               ylim=(0, 100.5))
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize="small")
    fig.suptitle(title)
    return _save(fig, path)


def error_rejection_curves(
    data: Mapping[str, Mapping[str, tuple[np.ndarray, np.ndarray]]], path: Path,
    title: str = "Error vs rejection",
) -> Path:
    """`data[test_set][method]` = (rejection fractions, error rates in percent)."""
    fig, axes = _grid(len(data))
    for ax, (test_set, by_method) in zip(axes, data.items()):
        for method, (rejection, error) in by_method.items():
            ax.plot(100 * np.asarray(rejection), error, label=method)
        ax.set(title=test_set, xlabel="rejected (%)", ylabel="error among kept (%)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize="small")
    fig.suptitle(title)
    return _save(fig, path)


def ensemble_size_ablation(
    gains: Mapping[str, Mapping[str, Sequence[float]]], sizes: Sequence[int], path: Path,
    title: str = "Ensemble size: gain over Standard",
) -> Path:
    """`gains[metric][test_set]` = gain over Standard for each ensemble size in `sizes`."""
    fig, axes = _grid(len(gains), width=5.0)
    for ax, (metric, by_set) in zip(axes, gains.items()):
        for test_set, values in by_set.items():
            ax.plot(sizes, values, marker="o", label=test_set)
        ax.axhline(0, color="k", lw=0.8)
        ax.set(title=metric, xlabel="ensemble members M", ylabel=f"Δ {metric} (points)")
        ax.set_xticks(list(sizes))
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize="small")
    fig.suptitle(title)
    return _save(fig, path)


def rejection_map(
    positions: np.ndarray, correct: np.ndarray, uncertainty: np.ndarray,
    is_query: np.ndarray, path: Path, reject_fraction: float = 0.5,
    title: str = "In-session route",
) -> Path:
    """The route coloured by outcome when the most uncertain `reject_fraction` is rejected.

    positions (N, 2) northing/easting of every scan; the other arrays cover the queries only,
    in the order of `np.flatnonzero(is_query)`.
    """
    q = np.flatnonzero(is_query)
    n_reject = int(round(reject_fraction * len(q)))
    order = np.argsort(-np.asarray(uncertainty), kind="stable")
    rejected = np.zeros(len(q), bool)
    rejected[order[:n_reject]] = True
    correct = np.asarray(correct, bool)
    fig, ax = plt.subplots(figsize=(6, 6))
    ax.plot(positions[:, 1], positions[:, 0], color="0.8", lw=1, zorder=1, label="route")
    groups = (
        ("correct", ~rejected & correct, "tab:green"),
        ("incorrect (accepted)", ~rejected & ~correct, "tab:red"),
        ("rejected", rejected, "tab:gray"),
    )
    for label, mask, color in groups:
        pts = positions[q[mask]]
        ax.scatter(pts[:, 1], pts[:, 0], s=8, color=color, label=f"{label} ({mask.sum()})",
                   zorder=2)
    ax.set(title=f"{title}: {int(100 * reject_fraction)}% most uncertain rejected",
           xlabel="easting (m)", ylabel="northing (m)", aspect="equal")
    ax.legend(fontsize="small", loc="best")
    return _save(fig, path)


def architecture_ablation(
    gains: Mapping[str, Mapping[str, Mapping[str, float]]], path: Path,
    title: str = "Ensembles minus Standard, per network",
) -> Path:
    """The paper's Figure 4. `gains[metric][network][test_set]` = Ensembles minus Standard."""
    fig, axes = _grid(len(gains), width=6.0)
    for ax, (metric, by_network) in zip(axes, gains.items()):
        networks = list(by_network)
        test_sets = list(dict.fromkeys(ts for v in by_network.values() for ts in v))
        width = 0.8 / max(len(networks), 1)
        x = np.arange(len(test_sets))
        for i, network in enumerate(networks):
            values = [by_network[network].get(ts, np.nan) for ts in test_sets]
            ax.bar(x + (i - (len(networks) - 1) / 2) * width, values, width, label=network)
        ax.axhline(0, color="k", lw=0.8)
        ax.set_xticks(x, test_sets, rotation=30, ha="right")
        ax.set(title=metric, ylabel=f"Δ {metric} (points)")
        ax.grid(alpha=0.3, axis="y")
    axes[0].legend(fontsize="small")
    fig.suptitle(title)
    return _save(fig, path)


def pareto(points: Mapping[str, tuple[float, float]], path: Path, metric: str = "AuROC",
           title: str = "Uncertainty quality vs cost") -> Path:
    """`points[method]` = (ms per query, metric)."""
    fig, ax = plt.subplots(figsize=(5, 4))
    for method, (ms, value) in points.items():
        ax.scatter([ms], [value])
        ax.annotate(method, (ms, value), textcoords="offset points", xytext=(4, 4))
    ax.set(title=title, xlabel="ms per query (batch 1)", ylabel=metric)
    ax.grid(alpha=0.3)
    return _save(fig, path)

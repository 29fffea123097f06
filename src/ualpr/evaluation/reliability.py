"""The reliability diagram: predicted P(correct) against how often the predictions were right.

Shared by the benchmark's report (one panel per test set) and loop closure (one panel per
recording), so a calibration reads the same everywhere. Styled by `ualpr.plotstyle`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ualpr import plotstyle  # noqa: E402
from ualpr.evaluation.metrics import (  # noqa: E402
    calibrated_ece_band,
    expected_calibration_error,
    reliability_bins,
)
from ualpr.fileio import atomic_path  # noqa: E402


def reliability_diagrams(
    data: Mapping[str, Mapping[str, tuple[np.ndarray, np.ndarray]]], path: Path,
    title: str = "Reliability of P(correct)", bins: int = 15, name: Callable[[str], str] = str,
) -> Path:
    """`data[panel][method]` = (correct, predicted P(correct)): per panel (a test set, a
    recording) the observed share correct against the mean prediction in equal-mass bins, the
    diagonal of perfect calibration, and each method's ECE with the band a calibrated model
    with the same predictions scores (`metrics.calibrated_ece_band`) in its legend entry.
    `name(method)`: how the legend names a method (the report passes its display names)."""
    with matplotlib.rc_context(plotstyle.TEXT):  # legible on a page 800 px wide
        return _draw(data, path, title, bins, name)


def _draw(data: Mapping[str, Mapping[str, tuple[np.ndarray, np.ndarray]]], path: Path,
          title: str, bins: int, name: Callable[[str], str]) -> Path:
    cols = min(len(data), 3)
    rows = (len(data) + cols - 1) // cols
    side = min(3.6, (plotstyle.MAX_WIDTH_IN - 0.6) / cols)
    methods = max((len(by_method) for by_method in data.values()), default=1)
    legend_in = 0.45 * (methods + 1)  # each panel's own legend (its ECEs) under it
    fig, grid = plt.subplots(rows, cols, figsize=(side * cols, (side + legend_in) * rows),
                             squeeze=False)
    axes = list(grid.flat)
    for ax in axes[len(data):]:
        ax.set_visible(False)
    for ax, (panel, by_method) in zip(axes, data.items()):
        ax.plot([0, 100], [0, 100], color=plotstyle.REFERENCE, linewidth=0.8, linestyle=":",
                label="perfectly calibrated", zorder=1)
        for rank, (method, (correct, p)) in enumerate(by_method.items()):
            mean_p, share, _ = reliability_bins(correct, p, bins)
            if not len(mean_p):
                continue
            ece = expected_calibration_error(correct, p, bins)
            _, hi = calibrated_ece_band(p, bins)
            ax.plot(100 * mean_p, 100 * share, label=f"{name(method)}\nECE {ece:.1f} "
                    f"(calibrated ≤ {hi:.1f})", **plotstyle.method_style(method).line(rank))
        ax.set(title=panel, xlabel="predicted P(correct) (%)", ylabel="observed correct (%)",
               xlim=(0, 100), ylim=(0, 100.5))
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.25), frameon=False)  # its ECEs
    fig.suptitle(title)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path

"""The route figure of a session: where closures were accepted, rejected, or had no match."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def route_figure(path: Path, result: Any, loc: Any, radius_m: float) -> Path:
    """A `SessionResult`'s scans along the route (easting, northing), coloured by decision:
    accepted and within `radius_m` of the truth, accepted but wrong, rejected although a true
    match existed, rejected with no true match, and no candidate at all (an empty window);
    accepted closures are drawn as lines to the place they matched. In metres from the first
    scan (no axis offset), equal aspect, the legend right of the axes. Written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ualpr import plotstyle
    from ualpr.fileio import atomic_path

    xy = result.recording.positions()
    map_xy = loc.positions
    groups: dict[str, list[int]] = {"accepted, right": [], "accepted, wrong": [],
                                    "rejected, true match existed": [],
                                    "rejected, no true match": [], "no candidate": []}
    for i, hit in enumerate(result.hits):
        n = int(result.eligible[i])
        if not hit.found:
            groups["no candidate"].append(i)
            continue
        right = float(np.hypot(*(map_xy[hit.index] - xy[i]))) <= radius_m
        if hit.accepted:
            groups["accepted, right" if right else "accepted, wrong"].append(i)
        else:
            d = np.hypot(*(map_xy[:n] - xy[i]).T)
            groups["rejected, true match existed" if (d <= radius_m).any()
                   else "rejected, no true match"].append(i)
    o = plotstyle.OUTCOME
    style = {"accepted, right": (o["right"], "o", 14), "accepted, wrong": (o["wrong"], "X", 40),
             "rejected, true match existed": (o["missed"], "s", 12),
             "rejected, no true match": (o["rejected"], "o", 6),
             "no candidate": (o["none"], ".", 4)}
    # metres from the first scan: UTM northings (5.7e6 m) would need a '+5.735e6' axis offset
    origin = xy[0] if len(xy) else (map_xy.min(axis=0) if len(map_xy) else np.zeros(2))
    xy, map_xy = xy - origin, map_xy - origin
    fig, ax = plt.subplots(figsize=(8, 6), dpi=110)
    if result.mode == "localize":
        ax.scatter(map_xy[:, 1], map_xy[:, 0], s=4, c="0.85", label="map")
    for k, i in enumerate(groups["accepted, right"] + groups["accepted, wrong"]):
        j = result.hits[i].index
        ax.plot([xy[i, 1], map_xy[j, 1]], [xy[i, 0], map_xy[j, 0]], lw=0.4,
                c=plotstyle.REFERENCE, zorder=1, label=None if k else "accepted: scan to match")
    for label, rows in groups.items():
        if rows:
            color, marker, size = style[label]
            ax.scatter(xy[rows, 1], xy[rows, 0], s=size, c=color, marker=marker, zorder=2,
                       label=f"{label} ({len(rows)})")
    cal = ("uncalibrated: nothing accepted" if loc.threshold is None
           else f"accept U <= {loc.threshold:.4g}")
    ax.set_title(f"{result.mode}: {result.recording.name}, {loc.method.name} ({cal})",
                 fontsize=9)
    ax.set_xlabel("east of the first scan (m)")
    ax.set_ylabel("north of the first scan (m)")
    ax.set_aspect("equal", adjustable="datalim")
    plotstyle.plain_axes(ax)
    if ax.get_legend_handles_labels()[1]:
        plotstyle.legend_right(ax, fontsize=7)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", bbox_inches="tight")
    plt.close(fig)
    return path

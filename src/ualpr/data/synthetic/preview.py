"""`ualpr generate --preview`: pictures to judge a world's realism by eye (matplotlib, Agg).

Drawn in the figures' shared look (`ualpr.plotstyle`: Okabe-Ito colours, legends outside the
axes), with units on every axis and a colour bar saying what the colours mean.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ualpr import plotstyle
from ualpr.data.formats import load_submap_xyz
from ualpr.fileio import atomic_path

if TYPE_CHECKING:
    from ualpr.data.synthetic.plan import EnvPlan, RunPlan

_C = plotstyle.OKABE_ITO
TREE, POLE, WATER, TEST_REGION = _C["bluish green"], _C["reddish purple"], _C["sky blue"], \
    _C["vermillion"]
MAX_RUNS_IN_LEGEND = 13


def write_previews(plans: list[EnvPlan], out: Path) -> list[str]:
    """Per environment: the map with every trajectory, and a few submaps from above and the side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = out / "preview"
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for plan in plans:
        for name, draw in ((f"{plan.world.name}_map.png", lambda p=plan: map_figure(p)),
                           (f"{plan.world.name}_submaps.png",
                            lambda p=plan: submaps_figure(p, out))):
            fig = draw()
            if fig is None:
                continue
            path = folder / name
            try:
                with atomic_path(path) as tmp:  # a kill mid-save leaves no half-written PNG
                    fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")
            finally:
                plt.close(fig)
            written.append(str(path.relative_to(out)))
    return written


def map_figure(plan: EnvPlan) -> Any:
    """The world from above in metres from its origin: buildings and objects shaded by their
    height (colour bar), trees, poles, water, the test regions and every run's poses."""
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection
    from matplotlib.colors import ListedColormap
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    w = plan.world
    fig, ax = plt.subplots(figsize=(10, 10 * (w.extent[3] - w.extent[1] + 1)
                                    / (w.extent[2] - w.extent[0] + 1) + 0.5))
    sc = w.scene
    features: list[Any] = []
    if sc.water is not None:
        ny, nx = sc.water.shape
        x0, y0 = sc.water_origin
        ax.imshow(np.where(sc.water, 1.0, np.nan), origin="lower", alpha=0.5,
                  cmap=ListedColormap([WATER]), extent=(x0, x0 + nx * sc.water_cell_m,
                                                        y0, y0 + ny * sc.water_cell_m))
        features.append(Patch(color=WATER, alpha=0.5, label="water (no ground return)"))
    b = sc.boxes
    if len(b):
        c, s = np.cos(b[:, 2]), np.sin(b[:, 2])
        corners = []
        for sx, sy in ((1, 1), (1, -1), (-1, -1), (-1, 1)):
            dx, dy = sx * b[:, 3], sy * b[:, 4]
            corners.append(np.column_stack([b[:, 0] + dx * c - dy * s,
                                            b[:, 1] + dx * s + dy * c]))
        boxes = PolyCollection(np.stack(corners, axis=1), array=b[:, 6], cmap="Greys",
                               alpha=0.8, edgecolors="none")
        boxes.set_clim(0, max(float(b[:, 6].max()), 1.0))
        ax.add_collection(boxes)
        bar = fig.colorbar(boxes, ax=ax, fraction=0.035, pad=0.02)
        bar.set_label("buildings and objects: top height (m)")
    e = sc.ellipsoids
    if len(e):
        ax.scatter(e[:, 0], e[:, 1], s=(e[:, 3] * 1.2) ** 2, c=TREE, alpha=0.5, lw=0)
        features.append(Line2D([], [], ls="", marker="o", color=TREE, alpha=0.5,
                               label="tree crowns"))
    cyl = sc.cylinders
    if len(cyl):
        ax.scatter(cyl[:, 0], cyl[:, 1], s=1, c=POLE, lw=0)
        features.append(Line2D([], [], ls="", marker=".", color=POLE, label="poles, trunks"))
    for x0, y0, x1, y1 in plan.test_regions:
        ax.add_patch(plt.Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, ec=TEST_REGION,
                                   lw=1.5, ls="--"))
    if plan.test_regions:
        features.append(Patch(fill=False, ec=TEST_REGION, ls="--", label="test regions"))
    runs = [r for r in plan.runs() if r.poses]
    styles = plotstyle.category_styles(f"{r.folder}/{r.submap_dir}" for r in runs)
    for rank, run in enumerate(runs):
        xy = np.array([[p.x, p.y] for p in run.poses])
        name = f"{run.folder}/{run.submap_dir}"
        kw = styles[name].line(rank)
        ax.plot(xy[:, 0], xy[:, 1], color=kw["color"], ls=kw["linestyle"],
                lw=kw["linewidth"] * 0.5, label=name if len(runs) <= MAX_RUNS_IN_LEGEND else None)
    ax.set_xlim(w.extent[0], w.extent[2])
    ax.set_ylim(w.extent[1], w.extent[3])
    ax.set_aspect("equal")
    ax.set_xlabel("x, east of the world's origin (m)")
    ax.set_ylabel("y, north of the world's origin (m)")
    plotstyle.plain_axes(ax)
    north0, east0 = w.utm_origin
    ax.set_title(f"{w.name} ({w.style}): the world from above, {len(runs)} runs", pad=16)
    ax.text(0, 1.01, f"The location CSVs add the origin (northing {north0:.0f} m, easting "
            f"{east0:.0f} m); the test regions hold the evaluation submaps.", fontsize=7,
            transform=ax.transAxes, va="bottom")
    handles, _ = ax.get_legend_handles_labels()
    if len(runs) > MAX_RUNS_IN_LEGEND:
        handles.append(Line2D([], [], color=plotstyle.CYCLE[1], label=f"{len(runs)} runs"))
    ax.legend(handles=features + handles, loc="upper left", bbox_to_anchor=(0, -0.08),
              ncols=3, fontsize=7, frameon=False)
    return fig


def _submap_unit(run: RunPlan) -> tuple[float, str]:
    """How stored coordinates become the axes' unit: MulRan-style .npy are in km (x1000 -> m);
    PointNetVLAD-style .bin are divided by the submap's largest |coordinate| (no unit)."""
    return (1000.0, "m") if run.suffix == ".npy" else (1.0, "normalised")


def _submap_axes(run: RunPlan) -> tuple[str, str]:
    """The stored frame's x and y: MulRan-style .npy scans are in the sensor frame, the
    PointNetVLAD-style .bin submaps map-aligned (rotated by the scan's heading, as Oxford's)."""
    return ("x, forward", "y, left") if run.suffix == ".npy" else ("x, east", "y, north")


def submaps_figure(plan: EnvPlan, out: Path) -> Any:
    """Three submaps from above (coloured by height) and from the side (coloured by y); None
    when no run has poses."""
    import matplotlib.pyplot as plt

    runs = [r for r in plan.runs() if r.poses]
    if not runs:
        return None
    picks = [(runs[col % len(runs)], col * len(runs[col % len(runs)].poses) // 3)
             for col in range(3)]
    clouds = []
    for run, i in picks:
        scale, unit = _submap_unit(run)
        clouds.append((run.path(i), scale * load_submap_xyz(out / run.path(i)), unit,
                       _submap_axes(run)))
    units = {unit for _, _, unit, _ in clouds}
    unit = units.pop() if len(units) == 1 else "m or normalised"
    fig, axes = plt.subplots(2, 3, figsize=(15, 7.5))
    rows = []
    for col, (name, xyz, u, (x_axis, y_axis)) in enumerate(clouds):
        top, side = axes[0, col], axes[1, col]
        rows.append((top.scatter(xyz[:, 0], xyz[:, 1], s=0.5, c=xyz[:, 2], cmap="viridis"),
                     side.scatter(xyz[:, 0], xyz[:, 2], s=0.5, c=xyz[:, 1], cmap="viridis")))
        top.set_title(name.split("/", 1)[-1], fontsize=7)
        top.set(xlabel=f"{x_axis} ({u})", ylabel=f"{y_axis} ({u})", aspect="equal")
        side.set(xlabel=f"{x_axis} ({u})", ylabel=f"z, up ({u})", aspect="equal")
        for ax in (top, side):
            plotstyle.plain_axes(ax)
    y_axes = {axes_ for *_, axes_ in clouds}
    y_name = y_axes.pop()[1] if len(y_axes) == 1 else "y"
    for r, what in ((0, f"z, height ({unit})"), (1, f"{y_name} ({unit})")):
        lo = min(float(s[r].get_array().min()) for s in rows)
        hi = max(float(s[r].get_array().max()) for s in rows)
        for s in rows:
            s[r].set_clim(lo, hi)
        fig.colorbar(rows[0][r], ax=list(axes[r]), fraction=0.02, pad=0.01).set_label(what)
    frames = {"sensor frame" if axes_[0] == "x, forward" else "map-aligned"
              for *_, axes_ in clouds}
    fig.suptitle(f"{plan.world.name}: three submaps as stored ({' and '.join(sorted(frames))}, "
                 "centred on their mean): from above (top) and from the side (bottom)")
    return fig

"""`ualpr generate --preview`: pictures to judge a world's realism by eye (matplotlib, Agg)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ualpr.data.formats import load_submap_xyz
from ualpr.fileio import atomic_path

if TYPE_CHECKING:
    from ualpr.data.synthetic.plan import EnvPlan


def write_previews(plans: list[EnvPlan], out: Path) -> list[str]:
    """Per environment: the map with every trajectory, and a few submaps from above and the side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection

    folder = out / "preview"
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for plan in plans:
        w = plan.world
        fig, ax = plt.subplots(figsize=(10, 10 * (w.extent[3] - w.extent[1] + 1)
                                        / (w.extent[2] - w.extent[0] + 1) + 0.5))
        sc = w.scene
        if sc.water is not None:
            ny, nx = sc.water.shape
            x0, y0 = sc.water_origin
            ax.imshow(sc.water, origin="lower", cmap="Blues", alpha=0.35, vmin=0, vmax=1.5,
                      extent=(x0, x0 + nx * sc.water_cell_m, y0, y0 + ny * sc.water_cell_m))
        b = sc.boxes
        if len(b):
            c, s = np.cos(b[:, 2]), np.sin(b[:, 2])
            corners = []
            for sx, sy in ((1, 1), (1, -1), (-1, -1), (-1, 1)):
                dx, dy = sx * b[:, 3], sy * b[:, 4]
                corners.append(np.column_stack([b[:, 0] + dx * c - dy * s,
                                                b[:, 1] + dx * s + dy * c]))
            polys = np.stack(corners, axis=1)
            ax.add_collection(PolyCollection(polys, array=b[:, 6], cmap="Greys", alpha=0.8,
                                             edgecolors="none"))
        e = sc.ellipsoids
        ax.scatter(e[:, 0], e[:, 1], s=(e[:, 3] * 1.2) ** 2, c="forestgreen", alpha=0.5, lw=0)
        cyl = sc.cylinders
        ax.scatter(cyl[:, 0], cyl[:, 1], s=1, c="saddlebrown", lw=0)
        for x0, y0, x1, y1 in plan.test_regions:
            ax.add_patch(plt.Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, ec="red",
                                       lw=1.5, ls="--"))
        colours = plt.cm.tab10(np.linspace(0, 1, 10))
        for k, run in enumerate(plan.runs()):
            if not run.poses:
                continue
            xy = np.array([[p.x, p.y] for p in run.poses])
            ax.plot(xy[:, 0], xy[:, 1], ".", ms=2, color=colours[k % 10],
                    label=f"{run.folder}/{run.submap_dir}" if len(plan.runs()) < 14 else None)
        ax.set_xlim(w.extent[0], w.extent[2])
        ax.set_ylim(w.extent[1], w.extent[3])
        ax.set_aspect("equal")
        ax.set_title(f"{w.name} ({w.style}); red: test regions")
        if len(plan.runs()) < 14:
            ax.legend(fontsize=6, loc="upper right", markerscale=4)
        path = folder / f"{w.name}_map.png"
        with atomic_path(path) as tmp:  # a kill mid-save leaves no half-written PNG
            fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")
        plt.close(fig)
        written.append(str(path.relative_to(out)))

        runs = [r for r in plan.runs() if r.poses]
        picks = [(runs[k % len(runs)], int(j)) for k, j in
                 enumerate(np.linspace(0, 1, 3) * 0.999)] if runs else []
        if not picks:
            continue
        fig, axes = plt.subplots(2, 3, figsize=(15, 7))
        for col, (run, frac) in enumerate(picks):
            i = int(frac * (len(run.poses) - 1)) if frac else col * len(run.poses) // 3
            xyz = load_submap_xyz(out / run.path(i))
            top, side = axes[0, col], axes[1, col]
            top.scatter(xyz[:, 0], xyz[:, 1], s=0.5, c=xyz[:, 2], cmap="viridis")
            top.set_aspect("equal")
            top.set_title(run.path(i).split("/", 1)[-1], fontsize=7)
            side.scatter(xyz[:, 0], xyz[:, 2], s=0.5, c=xyz[:, 1], cmap="viridis")
            side.set_aspect("equal")
        path = folder / f"{w.name}_submaps.png"
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format="png", dpi=100, bbox_inches="tight")
        plt.close(fig)
        written.append(str(path.relative_to(out)))
    return written

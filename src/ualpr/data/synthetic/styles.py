"""Environment styles: each turns a seed into a distinct kind of place.

- `oldtown`: narrow irregular streets, continuous facades of varied height, towers, small squares.
- `suburb`: curving streets, detached houses set back behind hedges, many trees.
- `campus`: a wide regular grid, tall blocks, plazas and rows of trees along avenues.
- `riverside`: one road along a river (water gives no returns), sparse warehouses, open fields.

Place-specific structure (plot widths, heights, gaps, trees, poles) is drawn independently per
plot, so every stretch of street looks different and places can be recognised.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ualpr.data.synthetic.world import RoadGraph, World, WorldBuilder

STYLES = ("oldtown", "suburb", "campus", "riverside")


@dataclass(frozen=True)
class Streets:
    """A style's streets: junction spacing, street widths and the ends of each street that
    `frontage` keeps clear (a recording's route roads are laid out to the same measures)."""

    spacing_m: float
    width_m: tuple[float, float]
    clear_m: float


STREETS = {
    "oldtown": Streets(60.0, (6.0, 9.0), 6.0),
    "suburb": Streets(95.0, (7.0, 9.0), 7.0),
    "campus": Streets(140.0, (14.0, 20.0), 14.0),
    "riverside": Streets(80.0, (7.0, 8.0), 8.0),
}


def grid_roads(
    rng: np.random.Generator, size: tuple[float, float], spacing: float, jitter: float,
    drop: float, width: tuple[float, float],
) -> RoadGraph:
    """A jittered grid of streets with some edges removed (largest connected part kept)."""
    nx = max(2, int(round(size[0] / spacing)) + 1)
    ny = max(2, int(round(size[1] / spacing)) + 1)
    gx, gy = np.meshgrid(np.linspace(0, size[0], nx), np.linspace(0, size[1], ny), indexing="ij")
    nodes = np.column_stack([gx.ravel(), gy.ravel()]) + rng.uniform(-jitter, jitter, (nx * ny, 2))
    edges = []
    for i in range(nx):
        for j in range(ny):
            k = i * ny + j
            if i + 1 < nx:
                edges.append((k, k + ny))
            if j + 1 < ny:
                edges.append((k, k + 1))
    edges_arr = np.array(edges, np.int64)
    keep = rng.random(len(edges_arr)) >= drop
    edges_arr = edges_arr[keep]
    widths = rng.uniform(width[0], width[1], len(edges_arr))
    return _largest_component(RoadGraph(nodes, edges_arr, widths))


def _largest_component(g: RoadGraph) -> RoadGraph:
    label = -np.ones(len(g.nodes), np.int64)
    nb = g.neighbours()
    for start in range(len(g.nodes)):
        if label[start] >= 0:
            continue
        stack = [start]
        label[start] = start
        while stack:
            v = stack.pop()
            for w, _ in nb[v]:
                if label[w] < 0:
                    label[w] = start
                    stack.append(w)
    used = label[g.edges[:, 0]]
    if len(used) == 0:
        return g
    vals, counts = np.unique(used, return_counts=True)
    best = vals[np.argmax(counts)]
    keep = used == best
    node_keep = np.flatnonzero(label == best)
    remap = -np.ones(len(g.nodes), np.int64)
    remap[node_keep] = np.arange(len(node_keep))
    return RoadGraph(g.nodes[node_keep], remap[g.edges[keep]], g.widths[keep])


def frontage(
    roads: RoadGraph, rng: np.random.Generator, clear: float,
    place: Callable[[np.ndarray, np.ndarray, np.ndarray, float, float], float],
) -> None:
    """Walk both sides of every street, calling `place(point, along, outward, half_width, room)`
    for consecutive plots; `place` returns the plot length it used (room = what is left)."""
    for (a, b), w in zip(roads.edges, roads.widths):
        pa, pb = roads.nodes[a], roads.nodes[b]
        seg = pb - pa
        length = float(np.hypot(*seg))
        u = seg / max(length, 1e-9)
        for side in (-1.0, 1.0):  # each side walked in its own driving direction
            origin, along = (pa, u) if side > 0 else (pb, -u)
            n = np.array([-along[1], along[0]])
            s = clear + rng.uniform(0, 3)
            while s < length - clear:
                used = place(origin + along * s, along, n, 0.5 * w, length - clear - s)
                s += max(used, 1.0)


def _yaw(v: np.ndarray) -> float:
    return float(np.arctan2(v[1], v[0]))


# --------------------------------------------------------------------------- styles
def oldtown(rng: np.random.Generator, size: tuple[float, float],
            roads: RoadGraph | None = None) -> World:
    st = STREETS["oldtown"]
    if roads is None:
        roads = grid_roads(rng, size, st.spacing_m, jitter=14.0, drop=0.18, width=st.width_m)
    wb = WorldBuilder()
    sidewalk = 1.8

    def place(p: np.ndarray, u: np.ndarray, n: np.ndarray, hw: float, room: float) -> float:
        if rng.random() < 0.06:  # an alley or a gap between houses
            return float(rng.uniform(2.5, 6.0))
        length = float(min(rng.uniform(6.0, 15.0), max(room, 3.0)))
        depth = float(rng.uniform(9.0, 16.0))
        height = float(rng.choice([rng.uniform(8, 13), rng.uniform(12, 19)], p=[0.6, 0.4]))
        if rng.random() < 0.03:
            height = float(rng.uniform(25, 40))  # church tower, town hall
        setback = hw + sidewalk + rng.uniform(0.0, 0.6)
        c = p + u * length / 2 + n * (setback + depth / 2)
        wb.building(c[0], c[1], _yaw(u), length - rng.uniform(0, 0.3), depth, height, rng,
                    refl=0.3, roof=0.6, details=0.35)
        if rng.random() < 0.12:  # bollard or lamp at the kerb
            q = p + n * (hw + 0.4)
            if rng.random() < 0.5:
                wb.pole(q[0], q[1], rng.uniform(3.5, 5.0), 0.08)
            else:
                wb.cylinder(q[0], q[1], 0.12, 0.0, 0.9, 0.5)
        return length

    frontage(roads, rng, clear=st.clear_m, place=place)
    _squares(wb, roads, rng, count=max(1, int(size[0] * size[1] / 120_000)))
    wb.keep_clear_of(roads)
    return World("", "oldtown", wb.build(0.12), roads, np.array(wb.foliage, bool),
                 (0.0, 0.0, size[0], size[1]), parking_rate=0.45, pedestrian_rate=4.0,
                 sidewalk_m=sidewalk)


def _squares(wb: WorldBuilder, roads: RoadGraph, rng: np.random.Generator, count: int) -> None:
    """Open squares at some junctions: a fountain or monument, a few trees, benches."""
    picks = rng.choice(len(roads.nodes), size=min(count, len(roads.nodes)), replace=False)
    for k in picks:
        c = roads.nodes[k] + rng.normal(0, 8, 2)
        wb.cylinder(c[0], c[1], rng.uniform(1.5, 3.5), 0.0, rng.uniform(0.8, 4.0), 0.5)
        for _ in range(int(rng.integers(2, 6))):
            q = c + rng.normal(0, 10, 2)
            wb.tree(q[0], q[1], rng, height=7, crown=2.2)


def suburb(rng: np.random.Generator, size: tuple[float, float],
           roads: RoadGraph | None = None) -> World:
    st = STREETS["suburb"]
    if roads is None:
        roads = grid_roads(rng, size, st.spacing_m, jitter=20.0, drop=0.12, width=st.width_m)
    wb = WorldBuilder()

    def place(p: np.ndarray, u: np.ndarray, n: np.ndarray, hw: float, room: float) -> float:
        plot = float(rng.uniform(17.0, 28.0))
        if room < 12.0:
            return plot
        plot = min(plot, room)
        yaw = _yaw(u) + rng.normal(0, 0.08)
        if rng.random() < 0.9:
            length = float(rng.uniform(8.0, max(8.5, min(14.0, plot - 3))))
            depth = float(rng.uniform(8.0, 12.0))
            setback = hw + rng.uniform(6.0, 11.0)
            off = rng.uniform(-0.15, 0.15) * plot
            c = p + u * (plot / 2 + off) + n * (setback + depth / 2)
            wb.building(c[0], c[1], yaw, length, depth, float(rng.uniform(4.5, 8.0)), rng,
                        refl=0.4, roof=0.85, details=0.1)
            if rng.random() < 0.35:  # garage or shed beside the house
                g = c + u * (length / 2 + 3.5) * rng.choice([-1, 1]) + n * rng.uniform(-2, 2)
                wb.box(g[0], g[1], yaw, 5.5, 6.0, 0.0, rng.uniform(2.5, 3.2), 0.45)
        if rng.random() < 0.6:  # front hedge or fence with a gap for the drive
            q = p + u * plot * 0.55 + n * (hw + 2.3)
            wb.box(q[0], q[1], _yaw(u), plot * rng.uniform(0.5, 0.8), rng.uniform(0.5, 1.0), 0.0,
                   rng.uniform(0.9, 1.9), 0.25)
        for _ in range(int(rng.poisson(1.6))):  # garden trees, front and back
            q = p + u * rng.uniform(0, plot) + n * (hw + rng.choice([rng.uniform(3, 6),
                                                                      rng.uniform(20, 30)]))
            wb.tree(q[0], q[1], rng, height=float(rng.uniform(5, 12)), crown=2.8)
        for _ in range(int(rng.poisson(0.8))):  # bushes
            q = p + u * rng.uniform(0, plot) + n * (hw + rng.uniform(3, 8))
            r = float(rng.uniform(0.6, 1.4))
            wb.ellipsoid(q[0], q[1], r * 0.8, r, r * 0.8, 0.25)
        if rng.random() < 0.3:  # street tree or lamp on the verge
            q = p + u * rng.uniform(0, plot) + n * (hw + 1.0)
            if rng.random() < 0.6:
                wb.tree(q[0], q[1], rng, height=9, crown=3.0)
            else:
                wb.pole(q[0], q[1], rng.uniform(5, 7), 0.1)
        return plot

    frontage(roads, rng, clear=st.clear_m, place=place)
    wb.keep_clear_of(roads)
    return World("", "suburb", wb.build(0.14), roads, np.array(wb.foliage, bool),
                 (0.0, 0.0, size[0], size[1]), parking_rate=0.12, pedestrian_rate=0.8,
                 sidewalk_m=2.0)


def campus(rng: np.random.Generator, size: tuple[float, float],
           roads: RoadGraph | None = None) -> World:
    st = STREETS["campus"]
    if roads is None:
        roads = grid_roads(rng, size, st.spacing_m, jitter=4.0, drop=0.05, width=st.width_m)
    wb = WorldBuilder()

    def place(p: np.ndarray, u: np.ndarray, n: np.ndarray, hw: float, room: float) -> float:
        if room < 15.0:
            return room + 1.0
        if rng.random() < 0.15:  # plaza: open paving, a sculpture, benches, lamps
            span = float(min(rng.uniform(30, 55), room))
            c = p + u * span / 2 + n * (hw + rng.uniform(12, 25))
            wb.box(c[0], c[1], _yaw(u), rng.uniform(1, 4), rng.uniform(1, 4), 0.0,
                   rng.uniform(1.5, 5.0), 0.6)
            for _ in range(int(rng.integers(2, 6))):
                q = c + rng.normal(0, 8, 2)
                wb.box(q[0], q[1], _yaw(u) + rng.choice([0, np.pi / 2]), 2.0, 0.6, 0.0, 0.5, 0.4)
                q = c + rng.normal(0, 10, 2)
                wb.pole(q[0], q[1], 4.0, 0.08)
            return span
        length = float(min(rng.uniform(25, 70), room))
        depth = float(rng.uniform(18, 45))
        height = float(rng.choice([rng.uniform(12, 25), rng.uniform(25, 60)], p=[0.6, 0.4]))
        setback = hw + rng.uniform(3, 8)
        c = p + u * length / 2 + n * (setback + depth / 2)
        wb.building(c[0], c[1], _yaw(u), length - rng.uniform(0, 2), depth, height, rng,
                    refl=0.5, roof=0.2, details=0.0)
        if rng.random() < 0.35:  # a lower podium or wing in front
            c2 = p + u * length * rng.uniform(0.3, 0.7) + n * (setback - 2)
            wb.box(c2[0], c2[1], _yaw(u), length * rng.uniform(0.3, 0.6), 6, 0.0,
                   rng.uniform(4, 8), 0.45)
        return length + float(rng.uniform(2, 10))

    frontage(roads, rng, clear=st.clear_m, place=place)
    # rows of avenue trees and light poles, regular like a planned campus, with missing ones
    for (a, b), w in zip(roads.edges, roads.widths):
        pa, pb = roads.nodes[a], roads.nodes[b]
        length = float(np.hypot(*(pb - pa)))
        u = (pb - pa) / max(length, 1e-9)
        n = np.array([-u[1], u[0]])
        for side in (-1.0, 1.0):
            if rng.random() < 0.75:
                for s in np.arange(12.0, length - 12.0, rng.uniform(8, 11)):
                    if rng.random() < 0.85:
                        q = pa + u * s + n * side * (w / 2 + 2.5)
                        wb.tree(q[0], q[1], rng, height=9, crown=2.6)
            for s in np.arange(20.0, length - 10.0, 30.0):
                q = pa + u * s + n * side * (w / 2 + 0.7)
                wb.pole(q[0], q[1], 8.0, 0.12, arm=1.8, yaw=_yaw(-n * side))
    for k, p in enumerate(roads.nodes):  # traffic lights at junctions
        if k % 2 == 0:
            wb.pole(p[0] + 10, p[1] + 10, 6.0, 0.15, arm=5.0, yaw=np.pi)
    wb.keep_clear_of(roads)
    return World("", "campus", wb.build(0.16), roads, np.array(wb.foliage, bool),
                 (0.0, 0.0, size[0], size[1]), parking_rate=0.25, pedestrian_rate=3.0,
                 sidewalk_m=4.0)


def _river_roads(rng: np.random.Generator, size: tuple[float, float],
                 width: tuple[float, float]) -> tuple[np.ndarray, np.ndarray, RoadGraph]:
    """The river road, the parallel back road and the cross streets joining them."""
    sx, sy = size
    river_y = 0.3 * sy
    xs = np.arange(0.0, sx + 1e-6, STREETS["riverside"].spacing_m)
    main = np.column_stack([xs, river_y + 12 * np.sin(xs / 230.0 + rng.uniform(0, 6))])
    back = np.column_stack([xs, river_y + rng.uniform(160, 200) + 8 * np.sin(xs / 170.0)])
    nodes = np.concatenate([main, back])
    m = len(xs)
    edges = [(i, i + 1) for i in range(m - 1)] + [(m + i, m + i + 1) for i in range(m - 1)]
    cross = sorted({0, m - 1, *rng.choice(np.arange(2, m - 2), size=max(1, m // 5), replace=False)})
    edges += [(int(i), int(m + i)) for i in cross]
    edges_arr = np.array(edges, np.int64)
    widths = np.where(np.arange(len(edges_arr)) < m - 1, width[1], width[0])
    return main, back, RoadGraph(nodes, edges_arr, widths)


def _embankment(wb: WorldBuilder, main: np.ndarray, rng: np.random.Generator) -> None:
    """The river side of the main road: railing posts, sparse trees and benches."""
    for i in range(len(main) - 1):
        a, b = main[i], main[i + 1]
        length = float(np.hypot(*(b - a)))
        u = (b - a) / length
        n = np.array([u[1], -u[0]])  # towards the river
        s = rng.uniform(0, 3)
        while s < length:
            q = a + u * s + n * 6.5
            if rng.random() < 0.92:
                wb.cylinder(q[0], q[1], 0.05, 0.0, 1.1, 0.7)
            s += 2.5
        for s in rng.uniform(0, length, rng.poisson(1.2)):
            q = a + u * s + n * rng.uniform(3, 5)
            wb.tree(q[0], q[1], rng, height=float(rng.uniform(6, 11)), crown=3.0)
        if rng.random() < 0.3:
            q = a + u * rng.uniform(0, length) + n * 4.5
            wb.box(q[0], q[1], _yaw(u), 2.0, 0.6, 0.0, 0.5, 0.4)


def riverside(rng: np.random.Generator, size: tuple[float, float],
              roads: RoadGraph | None = None) -> World:
    """A river road and a parallel back road joined by a few cross streets (so routes can loop).

    Given `roads` (a recording's route), no river: its land side lines them (warehouses, yards,
    fields, tree clusters) with power poles along every street."""
    st = STREETS["riverside"]
    sx, sy = size
    river_y = 0.3 * sy
    wb = WorldBuilder()
    river = roads is None
    if river:
        main, back, roads = _river_roads(rng, size, st.width_m)
        _embankment(wb, main, rng)
        pole_lines = list(zip(back[:-1], back[1:]))
    else:
        pole_lines = list(roads.nodes[roads.edges])

    def place(p: np.ndarray, u: np.ndarray, n: np.ndarray, hw: float, room: float) -> float:
        if river and n @ np.array([0.0, 1.0]) < 0 and abs(p[1] - river_y) < 40:
            return room + 1.0  # the river side is handled above
        kind = rng.choice(["warehouse", "field", "yard", "trees"], p=[0.35, 0.3, 0.15, 0.2])
        if kind == "warehouse":
            length = float(rng.uniform(25, 80))
            depth = float(rng.uniform(18, 45))
            c = p + u * length / 2 + n * (hw + rng.uniform(12, 35) + depth / 2)
            wb.building(c[0], c[1], _yaw(u), length, depth, float(rng.uniform(6, 14)), rng,
                        refl=0.55, roof=0.3, details=0.0)
            return length + float(rng.uniform(10, 40))
        if kind == "yard":  # stacked containers and a light mast
            length = float(rng.uniform(20, 45))
            for _ in range(int(rng.integers(3, 9))):
                q = p + u * rng.uniform(0, length) + n * (hw + rng.uniform(8, 25))
                lvl = int(rng.integers(1, 3))
                wb.box(q[0], q[1], _yaw(u) + rng.choice([0, np.pi / 2]), 6.1, 2.44, 0.0,
                       2.6 * lvl, rng.uniform(0.3, 0.7))
            q = p + u * length / 2 + n * (hw + 5)
            wb.pole(q[0], q[1], 15.0, 0.25)
            return length
        if kind == "trees":
            length = float(rng.uniform(20, 60))
            for _ in range(int(rng.integers(3, 12))):
                q = p + u * rng.uniform(0, length) + n * (hw + rng.uniform(4, 30))
                wb.tree(q[0], q[1], rng, height=float(rng.uniform(7, 15)), crown=3.5)
            return length
        length = float(rng.uniform(40, 120))  # open field behind a post-and-wire fence
        s = 0.0
        while s < length:
            q = p + u * s + n * (hw + 3.0)
            wb.cylinder(q[0], q[1], 0.07, 0.0, 1.3, 0.4)
            s += float(rng.uniform(2.8, 3.4))
        for _ in range(int(rng.poisson(0.7))):  # hay bales or a lone bush
            q = p + u * rng.uniform(0, length) + n * (hw + rng.uniform(10, 30))
            wb.cylinder(q[0], q[1], 0.75, 0.0, 1.2, 0.35)
        return length

    frontage(roads, rng, clear=st.clear_m, place=place)
    for a, b in pole_lines:  # power line poles (along the back road beside a river)
        u = (b - a) / np.hypot(*(b - a))
        for s in np.arange(rng.uniform(0, 10), np.hypot(*(b - a)), 45.0):
            q = a + u * s + np.array([-u[1], u[0]]) * 6.5
            wb.pole(q[0], q[1], 10.0, 0.15, arm=2.0, yaw=_yaw(u) + np.pi / 2)
    wb.keep_clear_of(roads)
    scene = wb.build(0.18)
    if river:
        cell = 2.0
        ny, nx = int(np.ceil(sy / cell)) + 1, int(np.ceil(sx / cell)) + 1
        ys = (np.arange(ny) + 0.5) * cell
        xs_c = (np.arange(nx) + 0.5) * cell
        bank = np.interp(xs_c, main[:, 0], main[:, 1]) - 9.0  # water from 9 m off the centre
        scene.water = ys[:, None] < bank[None, :]
        scene.water_origin, scene.water_cell_m = (0.0, 0.0), cell
        # drop anything standing in the water
        keep_b = scene.boxes[:, 1] > np.interp(scene.boxes[:, 0], main[:, 0], main[:, 1]) - 9.0
        scene.boxes = scene.boxes[keep_b]
    return World("", "riverside", scene, roads, np.array(wb.foliage, bool),
                 (0.0, 0.0, sx, sy), parking_rate=0.04, pedestrian_rate=0.5, sidewalk_m=2.5)


_BUILDERS: dict[str, Callable[..., World]] = {
    "oldtown": oldtown, "suburb": suburb, "campus": campus, "riverside": riverside,
}


def build_world(name: str, style: str, seed: np.random.SeedSequence,
                size: tuple[float, float], roads: RoadGraph | None = None) -> World:
    """The world of environment `name` in `style`, fully determined by `seed`: on the style's
    own streets, or lining `roads` (a recording's route) with the style's buildings."""
    world = _BUILDERS[style](np.random.default_rng(seed), size, roads)
    world.name = name
    return world

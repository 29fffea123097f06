"""A world: primitives (the lidar's scene), the road graph routes follow, and per-run objects.

Worlds are built by the styles in `styles.py` through `WorldBuilder`; everything that differs
between repeated drives of the same place (parked cars, pedestrians, foliage, construction) is
sampled per run by `run_scene`, on top of the static world.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from ualpr.data.synthetic.lidar import Scene


@dataclass
class RoadGraph:
    """Streets as a graph: node positions (n, 2) and undirected edges (m, 2) with widths (m,)."""

    nodes: np.ndarray
    edges: np.ndarray
    widths: np.ndarray

    def neighbours(self) -> list[list[tuple[int, int]]]:
        """For each node, the (neighbour, edge index) pairs, sorted for determinism."""
        out: list[list[tuple[int, int]]] = [[] for _ in range(len(self.nodes))]
        for e, (a, b) in enumerate(self.edges):
            out[int(a)].append((int(b), e))
            out[int(b)].append((int(a), e))
        return [sorted(x) for x in out]

    def segment_distance(self, points: np.ndarray) -> np.ndarray:
        """(p, m) distances from points (p, 2) to every street's centre segment."""
        a = self.nodes[self.edges[:, 0]]
        b = self.nodes[self.edges[:, 1]]
        ab = b - a
        ap = points[:, None, :] - a[None]
        u = np.clip((ap * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-9), 0, 1)
        closest = a[None] + u[..., None] * ab[None]
        return np.linalg.norm(points[:, None, :] - closest, axis=-1)

    def _samples(self) -> tuple[cKDTree, np.ndarray]:
        """Centre lines sampled every 0.5 m (KD-tree) and the edge of each sample."""
        if not hasattr(self, "_sample_tree"):
            pts, owner = [], []
            for e, (i, j) in enumerate(self.edges):
                a, b = self.nodes[i], self.nodes[j]
                k = max(2, int(np.ceil(np.hypot(*(b - a)) / 0.5)) + 1)
                f = np.linspace(0, 1, k)[:, None]
                pts.append(a + f * (b - a))
                owner.append(np.full(k, e))
            self._sample_tree = cKDTree(np.concatenate(pts))
            self._sample_edge = np.concatenate(owner)
        return self._sample_tree, self._sample_edge

    def clearance(self, points: np.ndarray, k: int = 6) -> np.ndarray:
        """Distance of each point to the nearest street edge (kerb); negative on a street.

        Approximated on centre-line samples 0.5 m apart (error below 0.25 m), with the `k`
        nearest samples so a wider street a little farther away still counts.
        """
        if len(self.edges) == 0 or len(points) == 0:
            return np.full(len(points), np.inf)
        tree, edge = self._samples()
        k = min(k, tree.n)
        d, i = tree.query(np.asarray(points, np.float64).reshape(-1, 2), k=k)
        d, i = d.reshape(len(points), k), i.reshape(len(points), k)
        return (d - 0.5 * self.widths[edge[i]]).min(axis=1)

    def nearest_edge(self, points: np.ndarray) -> np.ndarray:
        tree, edge = self._samples()
        return edge[tree.query(np.asarray(points, np.float64).reshape(-1, 2))[1]]


@dataclass
class World:
    """A generated environment: static scene, streets, and what a run may vary."""

    name: str
    style: str
    scene: Scene
    roads: RoadGraph
    foliage: np.ndarray  # bool per ellipsoid: tree crowns and bushes that change with the season
    extent: tuple[float, float, float, float]  # xmin, ymin, xmax, ymax
    parking_rate: float = 0.3  # fraction of curb slots with a parked car
    pedestrian_rate: float = 2.0  # pedestrians per 100 m of street side
    sidewalk_m: float = 2.0
    utm_origin: tuple[float, float] = (5_735_000.0, 620_000.0)  # northing, easting of (0, 0)

    def run_scene(
        self, route: np.ndarray, rng: np.random.Generator, foliage_scale: float = 1.0,
        foliage_porosity: float = 0.3, construction_rate: float = 0.02,
    ) -> Scene:
        """The static scene as one drive along `route` (k, 2 polyline) sees it.

        Crowns are scaled by the season; cars, pedestrians and construction sites are sampled
        along the route only, so the cost does not grow with the world.
        """
        scene = self.scene
        ell = scene.ellipsoids.copy()
        f = self.foliage
        ell[f, 3] *= foliage_scale
        ell[f, 4] *= foliage_scale
        ell[f, 6] = foliage_porosity
        base = Scene(scene.boxes, scene.cylinders, ell, scene.ground_reflectance,
                     scene.water, scene.water_origin, scene.water_cell_m)
        extra = WorldBuilder()
        half_width = self._route_half_widths(route)
        for (a, b), hw in zip(zip(route[:-1], route[1:]), half_width):
            seg = b - a
            length = float(np.hypot(*seg))
            if length < 1e-6:
                continue
            u = seg / length
            n = np.array([-u[1], u[0]])
            yaw = float(np.arctan2(u[1], u[0]))
            for side in (-1.0, 1.0):
                slots = np.arange(4.0, length - 4.0, 6.5)
                parked = slots[rng.random(len(slots)) < self.parking_rate]
                for s in parked:
                    p = a + u * (s + rng.uniform(-0.8, 0.8)) + n * side * (hw - 1.1)
                    extra.car(p[0], p[1], yaw + rng.normal(0, 0.03), rng)
                n_ped = rng.poisson(self.pedestrian_rate * length / 100.0)
                for s in rng.uniform(0, length, n_ped):
                    p = a + u * s + n * side * (hw + rng.uniform(0.4, self.sidewalk_m))
                    extra.cylinder(p[0], p[1], rng.uniform(0.2, 0.3), 0.0,
                                   rng.uniform(1.55, 1.9), 0.35)
            for s in rng.uniform(0, length, rng.poisson(construction_rate * length / 100.0)):
                side = rng.choice([-1.0, 1.0])
                p = a + u * s + n * side * (hw - 1.5)
                extra.construction_site(p[0], p[1], yaw, rng)
        return base.merged(extra.build())

    def _route_half_widths(self, route: np.ndarray) -> np.ndarray:
        """Half width of the street each route segment runs along (nearest street centre)."""
        mids = 0.5 * (route[:-1] + route[1:])
        if len(mids) == 0:
            return np.zeros(0)
        return 0.5 * self.roads.widths[self.roads.nearest_edge(mids)]


@dataclass
class WorldBuilder:
    """Collects primitives; small helpers compose typical street furniture from them."""

    boxes: list[tuple[float, ...]] = field(default_factory=list)
    cylinders: list[tuple[float, ...]] = field(default_factory=list)
    ellipsoids: list[tuple[float, ...]] = field(default_factory=list)
    foliage: list[bool] = field(default_factory=list)

    def box(self, cx: float, cy: float, yaw: float, length: float, depth: float, z0: float,
            z1: float, refl: float) -> None:
        """A box of full `length` (along yaw) by `depth`, from z0 to z1."""
        self.boxes.append((cx, cy, yaw, length / 2, depth / 2, z0, z1, refl))

    def cylinder(self, cx: float, cy: float, r: float, z0: float, z1: float, refl: float) -> None:
        self.cylinders.append((cx, cy, r, z0, z1, refl))

    def ellipsoid(self, cx: float, cy: float, cz: float, r: float, rz: float, refl: float,
                  foliage: bool = True) -> None:
        self.ellipsoids.append((cx, cy, cz, r, rz, refl, 0.3 if foliage else 0.0, 0.0))
        self.foliage.append(foliage)

    def tree(self, x: float, y: float, rng: np.random.Generator, height: float = 8.0,
             crown: float = 2.5) -> None:
        """Trunk plus one or two crown lobes; sizes vary so no two trees look alike."""
        h = height * rng.uniform(0.75, 1.25)
        r = crown * rng.uniform(0.7, 1.3)
        self.cylinder(x, y, rng.uniform(0.12, 0.3), 0.0, h - r * 0.8, 0.3)
        self.ellipsoid(x, y, h - r * 0.7, r, r * rng.uniform(0.8, 1.3), 0.25)
        if rng.random() < 0.4:
            off = rng.normal(0, r * 0.4, 2)
            self.ellipsoid(x + off[0], y + off[1], h - r * 1.2, r * 0.7, r * 0.6, 0.25)

    def pole(self, x: float, y: float, height: float, r: float = 0.1, arm: float = 0.0,
             yaw: float = 0.0) -> None:
        """A street lamp or sign pole, optionally with a horizontal arm over the street."""
        self.cylinder(x, y, r, 0.0, height, 0.55)
        if arm > 0:
            self.box(x + np.cos(yaw) * arm / 2, y + np.sin(yaw) * arm / 2, yaw, arm, 0.25,
                     height - 0.3, height, 0.6)

    def building(self, cx: float, cy: float, yaw: float, length: float, depth: float,
                 height: float, rng: np.random.Generator, refl: float = 0.35,
                 roof: float = 0.5, details: float = 0.3) -> None:
        """A building block with an optional roof ridge and facade details (oriels, awnings)."""
        self.box(cx, cy, yaw, length, depth, 0.0, height, refl + rng.uniform(-0.08, 0.08))
        if rng.random() < roof:
            self.box(cx, cy, yaw, length * rng.uniform(0.7, 1.0), depth * rng.uniform(0.3, 0.6),
                     height, height + rng.uniform(1.5, 3.5), refl * 0.8)
        if rng.random() < details:  # oriel or balcony on the street (-depth) side
            u = np.array([np.cos(yaw), np.sin(yaw)])
            n = np.array([-u[1], u[0]])
            off = rng.uniform(-0.3, 0.3) * length
            p = np.array([cx, cy]) + u * off - n * (depth / 2 + 0.5)
            z0 = rng.uniform(3.0, max(3.5, height - 4))
            self.box(p[0], p[1], yaw, rng.uniform(2, 4), 1.0, z0, z0 + rng.uniform(1, 3), 0.4)
        if rng.random() < details:  # awning at shop level
            u = np.array([np.cos(yaw), np.sin(yaw)])
            n = np.array([-u[1], u[0]])
            p = np.array([cx, cy]) - n * (depth / 2 + 0.8)
            self.box(p[0], p[1], yaw, length * rng.uniform(0.4, 0.9), 1.6, 2.6, 3.0, 0.3)

    def car(self, x: float, y: float, yaw: float, rng: np.random.Generator) -> None:
        length = rng.uniform(3.8, 4.9)
        width = rng.uniform(1.7, 1.95)
        refl = rng.uniform(0.2, 0.8)
        self.box(x, y, yaw, length, width, 0.3, rng.uniform(0.95, 1.1), refl)
        self.box(x, y, yaw, length * 0.55, width * 0.9, 1.0, rng.uniform(1.4, 1.65), 0.1)

    def construction_site(self, x: float, y: float, yaw: float, rng: np.random.Generator) -> None:
        """Barriers, cones and a skip or container: the occasional change a map does not know."""
        u = np.array([np.cos(yaw), np.sin(yaw)])
        for k in range(int(rng.integers(3, 8))):
            p = np.array([x, y]) + u * (k * 2.1)
            self.box(p[0], p[1], yaw, 2.0, 0.3, 0.0, 1.0, 0.7)
        for k in range(int(rng.integers(2, 6))):
            p = np.array([x, y]) + u * (k * 2.0 + rng.uniform(-1, 1)) + rng.normal(0, 0.6, 2)
            self.cylinder(p[0], p[1], 0.15, 0.0, 0.75, 0.8)
        if rng.random() < 0.6:
            p = np.array([x, y]) - u * 5.0
            self.box(p[0], p[1], yaw, rng.uniform(4, 7), 2.4, 0.0, rng.uniform(1.5, 2.6), 0.4)

    def build(self, ground_reflectance: float = 0.15) -> Scene:
        return Scene(
            boxes=np.array(self.boxes, np.float64).reshape(-1, 8),
            cylinders=np.array(self.cylinders, np.float64).reshape(-1, 6),
            ellipsoids=np.array(self.ellipsoids, np.float64).reshape(-1, 8),
            ground_reflectance=ground_reflectance,
        )

    def keep_clear_of(self, roads: RoadGraph, margin: float = 0.3) -> None:
        """Drop primitives that would stand on a street (corners and centre tested)."""
        if len(roads.edges) == 0:
            return
        if self.boxes:
            b = np.array(self.boxes)
            c, s = np.cos(b[:, 2]), np.sin(b[:, 2])
            bad = roads.clearance(b[:, :2]) < margin
            for sx, sy in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
                dx, dy = sx * b[:, 3], sy * b[:, 4]
                corner = np.column_stack([b[:, 0] + dx * c - dy * s, b[:, 1] + dx * s + dy * c])
                bad |= roads.clearance(corner) < margin
            self.boxes = [x for x, k in zip(self.boxes, bad) if not k]
        if self.cylinders:
            c = np.array(self.cylinders)
            bad = roads.clearance(c[:, :2]) < c[:, 2]
            self.cylinders = [x for x, k in zip(self.cylinders, bad) if not k]
        if self.ellipsoids:
            e = np.array(self.ellipsoids)
            low = e[:, 2] - e[:, 4] < 4.5  # crowns above the street are fine, bushes are not
            bad = low & (roads.clearance(e[:, :2]) < e[:, 3])
            self.ellipsoids = [x for x, k in zip(self.ellipsoids, bad) if not k]
            self.foliage = [x for x, k in zip(self.foliage, bad) if not k]

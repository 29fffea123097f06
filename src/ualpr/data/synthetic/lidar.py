"""A simulated rotating lidar: an analytic ray caster over boxes, cylinders, ellipsoids and ground.

Pure numpy. Speed comes from azimuth (and elevation) binning: each primitive is tested only
against the rays of the columns its azimuth span covers and the beams its elevation span covers,
so a scan costs a few ray-primitive tests per ray instead of one per primitive in the world.
Those tests run a cache-sized chunk of primitives at a time, with each primitive's own terms
formed before they are repeated along its rays (twice as fast as one pass, the same bits); a
narrow view (the Avia's) tests boxes and poles only against the rays it has.
The scene is given in world coordinates; scans come back in the sensor frame (x forward, y left,
z up, origin at the optical centre), tilted by the platform's pitch and roll like a real mount.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

BOX, CYLINDER, ELLIPSOID = 0, 1, 2


@dataclass(frozen=True)
class LidarConfig:
    """Sensor model; defaults resemble a 64-beam Ouster OS1-64 (45 degree vertical FOV)."""

    beams: int = 64
    vfov_deg: tuple[float, float] = (-22.5, 22.5)
    columns: int = 1024
    max_range_m: float = 120.0
    min_range_m: float = 0.3
    mount_height_m: float = 1.9
    range_noise_m: float = 0.015
    dropout: float = 0.02  # probability of losing a return at zero range
    dropout_far: float = 0.25  # extra probability at max range (grows with (range / max)^2)
    hfov_deg: float = 360.0  # horizontal field of view, centred on +x (360: spinning)

    def beam_elevations(self) -> np.ndarray:
        """Beam elevation angles in radians, ascending, evenly spread over the vertical FOV."""
        lo, hi = np.deg2rad(self.vfov_deg)
        return np.linspace(lo, hi, self.beams)

    def column_azimuths(self) -> np.ndarray:
        """Column centre azimuths in radians over [-pi, pi)."""
        return -np.pi + (np.arange(self.columns) + 0.5) * (2 * np.pi / self.columns)


@dataclass
class Scene:
    """Static geometry in world coordinates (metres; x = easting, y = northing, z up, ground z=0).

    boxes: (n, 8) cx, cy, yaw, hx, hy, z0, z1, reflectance (yaw-rotated boxes, half extents).
    cylinders: (n, 6) cx, cy, r, z0, z1, reflectance (vertical).
    ellipsoids: (n, 8) cx, cy, cz, r, rz, reflectance, porosity, 0 (vertical axis; porosity is
    the chance a ray passes through foliage, whose hits scatter inside the crown).
    water: optional raster (bool, True = no ground return) with origin (x0, y0) and cell size.
    """

    boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 8)))
    cylinders: np.ndarray = field(default_factory=lambda: np.zeros((0, 6)))
    ellipsoids: np.ndarray = field(default_factory=lambda: np.zeros((0, 8)))
    ground_reflectance: float = 0.15
    water: np.ndarray | None = None
    water_origin: tuple[float, float] = (0.0, 0.0)
    water_cell_m: float = 2.0
    _tree: cKDTree | None = field(default=None, repr=False, compare=False)
    _bounds: np.ndarray | None = field(default=None, repr=False, compare=False)

    def merged(self, *others: Scene) -> Scene:
        """This scene plus the primitives of `others` (per-run objects); same ground and water."""
        return Scene(
            boxes=np.concatenate([self.boxes] + [o.boxes for o in others]),
            cylinders=np.concatenate([self.cylinders] + [o.cylinders for o in others]),
            ellipsoids=np.concatenate([self.ellipsoids] + [o.ellipsoids for o in others]),
            ground_reflectance=self.ground_reflectance,
            water=self.water, water_origin=self.water_origin, water_cell_m=self.water_cell_m,
        )

    @property
    def num_primitives(self) -> int:
        return len(self.boxes) + len(self.cylinders) + len(self.ellipsoids)

    def bounds(self) -> np.ndarray:
        """(n, 6): cx, cy, horizontal bounding radius, z low, z high, type, over all primitives."""
        if self._bounds is None:
            b, c, e = self.boxes, self.cylinders, self.ellipsoids
            self._bounds = np.concatenate([
                np.column_stack([b[:, 0], b[:, 1], np.hypot(b[:, 3], b[:, 4]), b[:, 5], b[:, 6],
                                 np.full(len(b), BOX)]),
                np.column_stack([c[:, 0], c[:, 1], c[:, 2], c[:, 3], c[:, 4],
                                 np.full(len(c), CYLINDER)]),
                np.column_stack([e[:, 0], e[:, 1], e[:, 3], e[:, 2] - e[:, 4], e[:, 2] + e[:, 4],
                                 np.full(len(e), ELLIPSOID)]),
            ]).reshape(-1, 6)
        return self._bounds

    def near(self, x: float, y: float, radius: float) -> np.ndarray:
        """Indices (into `bounds()`) of primitives whose footprint may come within `radius`."""
        bounds = self.bounds()
        if len(bounds) == 0:
            return np.zeros(0, np.int64)
        if self._tree is None:
            self._tree = cKDTree(bounds[:, :2])
        reach = radius + float(bounds[:, 2].max())
        idx = np.sort(np.asarray(self._tree.query_ball_point([x, y], reach), np.int64))
        d = np.hypot(bounds[idx, 0] - x, bounds[idx, 1] - y) - bounds[idx, 2]
        return idx[d < radius]

    def has_ground(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        if self.water is None:
            return np.ones(np.shape(x), bool)
        i = np.floor((np.asarray(y) - self.water_origin[1]) / self.water_cell_m).astype(np.int64)
        j = np.floor((np.asarray(x) - self.water_origin[0]) / self.water_cell_m).astype(np.int64)
        inside = (i >= 0) & (i < self.water.shape[0]) & (j >= 0) & (j < self.water.shape[1])
        wet = np.zeros(np.shape(x), bool)
        wet[inside] = self.water[i[inside], j[inside]]
        return ~wet


@dataclass(frozen=True)
class Pose:
    """Platform pose: position of the ground point below the sensor, heading, small tilts (rad)."""

    x: float
    y: float
    yaw: float
    pitch: float = 0.0
    roll: float = 0.0


@dataclass(frozen=True)
class Weather:
    """Per-run conditions scaling the sensor's noise and dropout (rain, fog)."""

    range_noise_scale: float = 1.0
    dropout_scale: float = 1.0
    max_range_m: float | None = None


def _tilt_matrix(pitch: float, roll: float) -> np.ndarray:
    """Sensor-to-level rotation for a platform pitched about y and rolled about x."""
    cp, sp, cr, sr = np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return ry @ rx


class Lidar:
    """Casts scans of a `Scene` with a fixed sensor model; reuse one instance for many scans."""

    _MAX_TILT = np.deg2rad(3.0)
    prune = True  # azimuth / elevation binning; False tests every primitive against every ray

    def __init__(self, config: LidarConfig | None = None) -> None:
        self.config = config or LidarConfig()
        c = self.config
        self.elevations = c.beam_elevations()
        self.azimuths = c.column_azimuths()
        el, az = np.meshgrid(self.elevations, self.azimuths, indexing="ij")
        # ray index = beam * columns + column; components apart, as contiguous 1-D arrays
        self.dirs_sensor = (
            (np.cos(el) * np.cos(az)).ravel(), (np.cos(el) * np.sin(az)).ravel(), np.sin(el).ravel()
        )
        self._dirs32 = tuple(a.astype(np.float32) for a in self.dirs_sensor)
        self._dirs_rows = np.column_stack(self.dirs_sensor)  # (rays, 3): one gather per point
        # rays outside a narrow horizontal view never return (none are dropped at 360 degrees,
        # so a spinning sensor's scans and random draws are unchanged)
        self.in_view = np.broadcast_to(
            np.abs(self.azimuths) <= np.deg2rad(c.hfov_deg) / 2 + 1e-12,
            (len(self.elevations), len(self.azimuths))).ravel()

    def scan(
        self, scene: Scene, pose: Pose, rng: np.random.Generator,
        weather: Weather = Weather(), max_range_m: float | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """One revolution: (N, 3) points in the sensor frame and (N,) reflectance in [0, 1].

        `max_range_m` (at most the sensor's) lets a caller that crops anyway skip far geometry;
        the result within that range is exactly what the full-range scan holds.
        """
        c = self.config
        limit = c.max_range_m if weather.max_range_m is None else min(c.max_range_m,
                                                                       weather.max_range_m)
        if max_range_m is not None:
            limit = min(limit, max_range_m)
        tilt = _tilt_matrix(pose.pitch, pose.roll)
        d32 = self._dirs32
        tilt32 = tilt.astype(np.float32)
        dirs = tuple(tilt32[i, 0] * d32[0] + tilt32[i, 1] * d32[1] + tilt32[i, 2] * d32[2]
                     for i in range(3))
        h = c.mount_height_m
        nrays = len(d32[0])

        # ground plane at z = -h in the level frame
        t = np.full(nrays, np.inf)
        refl = np.zeros(nrays)
        down = (dirs[2] < -1e-9) & self.in_view
        tg = np.where(down, -h / np.where(down, dirs[2], -1.0), np.inf)
        cy, sy = np.cos(pose.yaw), np.sin(pose.yaw)
        g = np.flatnonzero(tg < limit)
        gx = pose.x + tg[g] * (dirs[0][g] * cy - dirs[1][g] * sy)
        gy = pose.y + tg[g] * (dirs[0][g] * sy + dirs[1][g] * cy)
        ok = g[scene.has_ground(gx, gy)]
        t[ok] = tg[ok]
        refl[ok] = scene.ground_reflectance

        idx = scene.near(pose.x, pose.y, limit)
        if len(idx):
            self._cast_primitives(scene, idx, pose, dirs, h, limit, rng, t, refl)

        hit = np.isfinite(t) & (t < limit) & (t > c.min_range_m) & self.in_view
        r = t[hit]
        sigma = c.range_noise_m * weather.range_noise_scale
        r = r + rng.normal(0.0, sigma, len(r))
        p_drop = (c.dropout + c.dropout_far * (r / c.max_range_m) ** 2) * weather.dropout_scale
        keep = (rng.random(len(r)) >= p_drop) & (r > c.min_range_m)
        rays = np.flatnonzero(hit)[keep]
        rk = r[keep]
        points = self._dirs_rows[rays] * rk[:, None]
        reflectance = np.clip(refl[rays] + rng.normal(0.0, 0.03, len(rays)), 0.0, 1.0)
        return points, reflectance

    def _in_view(self, c0: np.ndarray, ncol: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Column spans (first column, count; they may wrap) cut to the horizontal view where
        they meet it in one piece, so the columns tested keep their order; empty where they
        miss it, whole where they meet it twice (a primitive around the sensor)."""
        columns = self.config.columns
        view = np.flatnonzero(self.in_view[:columns])  # beam 0's columns: the view's
        lo = np.stack([np.maximum(c0, view[0] + k) for k in (-columns, 0, columns)])
        hi = np.stack([np.minimum(c0 + ncol, view[-1] + 1 + k) for k in (-columns, 0, columns)])
        meets = hi > lo
        pieces = meets.sum(axis=0)
        first = (meets.argmax(axis=0), np.arange(len(c0)))
        one = pieces == 1
        return (np.where(one, lo[first], c0),
                np.where(one, (hi - lo)[first], np.where(pieces == 0, 0, ncol)))

    # ------------------------------------------------------------------ primitives
    def _cast_primitives(
        self, scene: Scene, idx: np.ndarray, pose: Pose, dirs: tuple[np.ndarray, ...], h: float,
        limit: float, rng: np.random.Generator, t: np.ndarray, refl: np.ndarray,
    ) -> None:
        c = self.config
        bounds = scene.bounds()[idx]
        cy, sy = np.cos(pose.yaw), np.sin(pose.yaw)
        dx, dy = bounds[:, 0] - pose.x, bounds[:, 1] - pose.y
        lx, ly = dx * cy + dy * sy, -dx * sy + dy * cy  # level-frame centres
        dist = np.hypot(lx, ly)
        rxy = bounds[:, 2]
        inside = dist <= rxy + 1e-6
        tilt = min(abs(pose.pitch) + abs(pose.roll), self._MAX_TILT)
        col_w = 2 * np.pi / c.columns
        half = np.where(inside, np.pi, np.arcsin(np.clip(rxy / np.maximum(dist, 1e-9), 0, 1)))
        half = half + col_w + 0.3 * tilt  # a tilted ray's azimuth shifts by ~ tilt * tan(el)
        az = np.arctan2(ly, lx)
        c0 = np.floor((az - half + np.pi) / col_w).astype(np.int64)
        c1 = np.floor((az + half + np.pi) / col_w).astype(np.int64)
        ncol = np.minimum(c1 - c0 + 1, c.columns)
        # elevation span over the footprint's nearest and farthest horizontal distance
        rho_lo = np.maximum(dist - rxy, 0.05)
        rho_hi = dist + rxy
        zlo, zhi = bounds[:, 3] - h, bounds[:, 4] - h
        el_lo = np.where(zlo < 0, np.arctan2(zlo, rho_lo), np.arctan2(zlo, rho_hi))
        el_hi = np.where(zhi >= 0, np.arctan2(zhi, rho_lo), np.arctan2(zhi, rho_hi))
        el_lo = np.where(inside, -np.pi / 2, el_lo)
        el_hi = np.where(inside, np.pi / 2, el_hi)
        margin = tilt + (self.elevations[1] - self.elevations[0] if c.beams > 1 else 0)
        b0 = np.searchsorted(self.elevations, el_lo - margin, side="left")
        b1 = np.searchsorted(self.elevations, el_hi + margin, side="right")
        nbeam = np.maximum(b1 - b0, 0)
        if not self.prune:  # every primitive against every ray (for testing the binning)
            c0, ncol = np.zeros_like(c0), np.full_like(ncol, c.columns)
            b0, nbeam = np.zeros_like(b0), np.full_like(nbeam, c.beams)
        # rays out of a narrow view never return: boxes and cylinders skip them (crowns test
        # theirs, as their random draws are made for every hit)
        viewed = (c0, ncol) if c.hfov_deg >= 360 or not self.prune else self._in_view(c0, ncol)
        spans = {BOX: viewed, CYLINDER: viewed, ELLIPSOID: (c0, ncol)}

        kinds = bounds[:, 5].astype(np.int64)
        offsets = np.concatenate([[0], np.cumsum([len(scene.boxes), len(scene.cylinders)])])
        f32 = np.float32
        hits: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # ray, range, reflectance
        for kind in (BOX, CYLINDER, ELLIPSOID):
            first, ncols = spans[kind]
            count = ncols * nbeam
            sel = np.flatnonzero((kinds == kind) & (count > 0))
            if len(sel) == 0:
                continue
            rows = idx[sel] - offsets[kind]
            plx, ply = lx[sel].astype(f32), ly[sel].astype(f32)
            if kind == BOX:
                p = scene.boxes[rows]
                yaw = p[:, 2] - pose.yaw
                cb, sb = np.cos(yaw).astype(f32), np.sin(yaw).astype(f32)
                ox, oy = -(plx * cb + ply * sb), -(-plx * sb + ply * cb)  # origin in box frame
                params = (cb, sb, ox, oy, p[:, 3].astype(f32), p[:, 4].astype(f32),
                          (p[:, 5] - h).astype(f32), (p[:, 6] - h).astype(f32))
                rf = p[:, 7]
            elif kind == CYLINDER:
                p = scene.cylinders[rows]
                params = (plx, ply, p[:, 2].astype(f32), (p[:, 3] - h).astype(f32),
                          (p[:, 4] - h).astype(f32))
                rf = p[:, 5]
            else:
                p = scene.ellipsoids[rows]
                params = (plx, ply, (p[:, 2] - h).astype(f32), p[:, 3].astype(f32),
                          p[:, 4].astype(f32))
                rf = p[:, 5]
            foliage = []
            for a, b in _chunks(count[sel]):
                n = count[sel[a:b]]
                ray = _pair_rays(first[sel[a:b]], ncols[sel[a:b]], b0[sel[a:b]],
                                 nbeam[sel[a:b]], c.columns)
                d = (dirs[0][ray], dirs[1][ray], dirs[2][ray])
                out = _HITS[kind](d, n, *(q[a:b] for q in params))
                owner = a + np.repeat(np.arange(b - a), n)
                if kind == ELLIPSOID:
                    foliage.append((ray, *out, owner))
                    continue
                good = np.flatnonzero(out < limit)
                hits.append((ray[good], out[good].astype(np.float64), rf[owner[good]]))
            if foliage:  # the crowns' random draws come for all their rays at once
                ray, tt, tfar, owner = (np.concatenate(v) for v in zip(*foliage))
                porosity = p[owner, 6]
                hitmask = np.flatnonzero(np.isfinite(tt))
                por = porosity[hitmask]
                if np.any(por > 0):  # foliage: hits scatter inside the crown, some pass through
                    u = rng.random(len(hitmask))
                    depth = (tfar[hitmask] - tt[hitmask]) * 0.5 * rng.random(len(hitmask))
                    sub = tt[hitmask] + depth * (por > 0)
                    sub[u < por] = np.inf
                    tt[hitmask] = sub
                good = np.flatnonzero(tt < limit)
                hits.append((ray[good], tt[good].astype(np.float64), rf[owner[good]]))
        for ray, tt, _ in hits:
            np.minimum.at(t, ray, tt)
        for ray, tt, rf in hits:  # the nearest hit's reflectance; of equals, the last one's
            win = tt == t[ray]
            refl[ray[win]] = rf[win]


_CHUNK = 16384  # ray-primitive pairs tested at once, so the temporaries stay in the CPU's cache


def _chunks(n: np.ndarray) -> list[tuple[int, int]]:
    """Consecutive groups [a, b) of primitives testing about `_CHUNK` rays between them (one
    testing more is a group of its own); `n`: the rays of each primitive."""
    group = (np.cumsum(n) - n) // _CHUNK
    starts = np.flatnonzero(np.diff(group, prepend=-1))
    return list(zip(starts.tolist(), np.append(starts[1:], len(n)).tolist()))


def _pair_rays(c0: np.ndarray, ncol: np.ndarray, b0: np.ndarray, nbeam: np.ndarray,
               columns: int) -> np.ndarray:
    """The rays each primitive is tested against, primitive by primitive, column by column,
    beam by beam: column `c0 + j` (wrapped) and beam `b0 + i` for j < ncol, i < nbeam.

    Built per (primitive, column) block first, so the only work per ray is two repeats and
    two additions (no division), as the binning's pairs number a few per ray.
    """
    block = np.repeat(np.arange(len(c0)), ncol)
    j = np.arange(len(block)) - np.repeat(np.cumsum(ncol) - ncol, ncol)
    base = b0[block] * columns + (c0[block] + j) % columns  # the ray of the block's first beam
    nb = nbeam[block]
    beam = np.arange(int(nb.sum())) - np.repeat(np.cumsum(nb) - nb, nb)
    return np.repeat(base, nb) + beam * columns


def _hit_boxes(
    d: tuple[np.ndarray, ...], n: np.ndarray, c: np.ndarray, s: np.ndarray,
    ox: np.ndarray, oy: np.ndarray, hx: np.ndarray, hy: np.ndarray, z0: np.ndarray,
    z1: np.ndarray,
) -> np.ndarray:
    """Entry distance of rays from the origin into yaw-rotated boxes (slab test); inf on a miss.

    Box parameters are per box (origin already in the box frame), `n` rays of each. Terms of
    a box alone are formed before they are repeated along its rays: the same float32 values as
    forming them per ray, for less work per ray.
    """
    c, s = np.repeat(c, n), np.repeat(s, n)
    dx = d[0] * c + d[1] * s
    dy = d[1] * c - d[0] * s
    with np.errstate(divide="ignore", invalid="ignore"):
        ix, iy, iz = 1.0 / dx, 1.0 / dy, 1.0 / d[2]
        ax, bx = np.repeat(-hx - ox, n) * ix, np.repeat(hx - ox, n) * ix
        ay, by = np.repeat(-hy - oy, n) * iy, np.repeat(hy - oy, n) * iy
        az, bz = np.repeat(z0, n) * iz, np.repeat(z1, n) * iz
        near = np.fmax(np.fmax(np.fmin(ax, bx), np.fmin(ay, by)), np.fmin(az, bz))
        far = np.fmin(np.fmin(np.fmax(ax, bx), np.fmax(ay, by)), np.fmax(az, bz))
    near[(near > far) | (near <= 0)] = np.inf
    return near


def _hit_cylinders(
    d: tuple[np.ndarray, ...], n: np.ndarray, cx: np.ndarray, cy: np.ndarray, r: np.ndarray,
    z0: np.ndarray, z1: np.ndarray,
) -> np.ndarray:
    """Entry distance into vertical cylinders (side wall or top cap); inf on a miss. Cylinder
    parameters (centre in the sensor's level frame) are per cylinder, `n` rays of each."""
    cc = np.repeat(cx**2 + cy**2 - r**2, n)
    cx, cy, r, z0, z1 = (np.repeat(v, n) for v in (cx, cy, r, z0, z1))
    a = d[0] ** 2 + d[1] ** 2
    b = -2.0 * (d[0] * cx + d[1] * cy)
    disc = b * b - 4 * a * cc
    with np.errstate(divide="ignore", invalid="ignore"):
        side = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
        z = side * d[2]
        side = np.where((disc >= 0) & (side > 0) & (z >= z0) & (z <= z1), side, np.inf)
        cap = z1 / d[2]
    px, py = cap * d[0] - cx, cap * d[1] - cy
    cap = np.where((d[2] < 0) & (cap > 0) & (px * px + py * py <= r * r), cap, np.inf)
    return np.minimum(side, cap)


def _hit_ellipsoids(
    d: tuple[np.ndarray, ...], n: np.ndarray, cx: np.ndarray, cy: np.ndarray, cz: np.ndarray,
    r: np.ndarray, rz: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Entry and exit distances into spheroids with vertical axis; inf on a miss. Spheroid
    parameters are per spheroid, `n` rays of each."""
    ox, oy, oz = -cx / r, -cy / r, -cz / rz
    cc = np.repeat(ox * ox + oy * oy + oz * oz - 1.0, n)
    ox, oy, oz, r, rz = (np.repeat(v, n) for v in (ox, oy, oz, r, rz))
    dx, dy, dz = d[0] / r, d[1] / r, d[2] / rz
    a = dx * dx + dy * dy + dz * dz
    b = 2.0 * (ox * dx + oy * dy + oz * dz)
    disc = b * b - 4 * a * cc
    sq = np.sqrt(np.maximum(disc, 0))
    near = (-b - sq) / (2 * a)
    far = (-b + sq) / (2 * a)
    ok = (disc >= 0) & (near > 0)
    return np.where(ok, near, np.inf), np.where(ok, far, np.inf)


_HITS = {BOX: _hit_boxes, CYLINDER: _hit_cylinders, ELLIPSOID: _hit_ellipsoids}

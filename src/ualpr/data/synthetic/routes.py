"""Route roads for long recordings (`ualpr generate --recording --route`) and the lane driven
along them.

A route is a graph of straight streets like a world's own, so a style (`styles.py`) lines it
with its buildings, trees and poles as it lines its grids, plus the corners driven over it. The
drive rounds every corner on a circular arc (heading continuous, turning radius at least
`MIN_RADIUS_M`) in the right-hand lane, and passes side streets without turning into them.

- out-and-back: a winding road (turns of at most 25 degrees, heading within 45 degrees of its
  general direction, so it never comes back near itself), a turning loop at its far end, and
  the same road back in the other lane: the way back revisits the way out in reverse.
- figure-eight: two round lobes joined by two straight roads crossing at `CROSSING_DEG`, driven
  lap after lap: each lap revisits the one before the same way, and each pass of the crossing
  revisits the previous pass in reverse (their headings differ by 180 - `CROSSING_DEG`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ualpr.data.synthetic.styles import Streets
from ualpr.data.synthetic.world import RoadGraph
from ualpr.errors import ConfigError

CORNER_RADIUS_M = 30.0  # arc rounding a bend of a winding road or a fork
MIN_LOBE_RADIUS_M = 25.0
MIN_RADIUS_M = 20.0  # the tightest arc any lane drives (a lobe's, less the lane offset)
CROSSING_DEG = 40.0
MAX_BEND_DEG = 25.0
MAX_HEADING_DEG = 45.0  # an out-and-back road's heading from its general direction
_SAMPLE_M = 0.25  # the lane's sampling: positions between samples are interpolated


@dataclass(frozen=True)
class Lane:
    """The driven lane sampled every ~0.25 m: arclength (m), positions (m), heading (rad,
    unwrapped, so it interpolates across the +-pi seam)."""

    s: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray

    @property
    def length_m(self) -> float:
        return float(self.s[-1])

    def at(self, stations: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """x, y, yaw at arclengths `stations` (within [0, length])."""
        return (np.interp(stations, self.s, self.xy[:, 0]),
                np.interp(stations, self.s, self.xy[:, 1]),
                np.interp(stations, self.s, self.yaw))


@dataclass(frozen=True)
class Route:
    """A route's streets (`roads`, side streets included, for a style to line) and its lane."""

    roads: RoadGraph
    closed: bool  # a lap, repeated (figure-eight); else driven once (out-and-back)
    lane: Lane
    streets: np.ndarray  # each driven street once, as a polyline (where cars are parked)


# --------------------------------------------------------------------------- geometry
def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _arc_corners(centre: np.ndarray, radius: float, start: float, sweep: float,
                 max_dev: float) -> np.ndarray:
    """Corners of the polygon circumscribing an arc (from angle `start`, signed `sweep`), few
    enough for long streets yet no more than `max_dev` outside the arc; rounding each corner
    with `radius` drives the arc exactly."""
    widest = 2 * np.arccos(1.0 / (1.0 + max_dev / radius))
    m = max(1, int(np.ceil(abs(sweep) / widest)))
    step = sweep / m
    angles = start + (np.arange(m) + 0.5) * step
    r = radius / np.cos(step / 2)
    return centre + r * np.column_stack([np.cos(angles), np.sin(angles)])


def _lane(corners: np.ndarray, radii: np.ndarray, closed: bool, right_m: float) -> Lane:
    """The corners' polygon with each corner rounded on an arc of its radius, offset `right_m`
    to the right of travel, sampled densely."""
    k = len(corners)
    idx = range(k) if closed else range(1, k - 1)
    arcs = {}
    for i in idx:
        u_in = _unit(corners[i] - corners[i - 1])
        u_out = _unit(corners[(i + 1) % k] - corners[i])
        turn = float(np.arctan2(u_in[0] * u_out[1] - u_in[1] * u_out[0], u_in @ u_out))
        if radii[i] > 0 and abs(turn) > 1e-9:
            arcs[i] = (turn, radii[i] * np.tan(abs(turn) / 2), u_in, u_out)
    if closed and 0 in arcs:
        raise ValueError("a closed route's first corner must be passed straight")
    xy: list[np.ndarray] = []
    yaw: list[np.ndarray] = []
    point = corners[0]
    heading = float(np.arctan2(*(corners[1] - corners[0])[::-1]))
    for i in list(range(1, k)) + ([0] if closed else []):
        turn, tan_len, u_in, u_out = arcs.get(i, (0.0, 0.0, None, None))
        start = corners[i] - _unit(corners[i] - corners[i - 1]) * tan_len
        straight = float(np.linalg.norm(start - point))
        if straight > 1e-9:  # from `point` up to the arc (its end excluded)
            n = int(np.ceil(straight / _SAMPLE_M))
            xy.append(point + (np.arange(n) / n)[:, None] * (start - point))
            yaw.append(np.full(n, heading))
        point = start
        if turn:
            radius = tan_len / np.tan(abs(turn) / 2)
            centre = start + np.sign(turn) * radius * np.array([-u_in[1], u_in[0]])
            n = int(np.ceil(radius * abs(turn) / _SAMPLE_M))
            h = heading + turn * np.arange(n) / n
            xy.append(centre - np.sign(turn) * radius * np.column_stack([-np.sin(h),
                                                                          np.cos(h)]))
            yaw.append(h)
            heading += turn
            point = corners[i] + u_out * tan_len
    xy.append(point[None])
    yaw.append(np.array([heading]))
    centre_xy, h = np.concatenate(xy), np.concatenate(yaw)
    lane_xy = centre_xy + right_m * np.column_stack([np.sin(h), -np.cos(h)])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(lane_xy, axis=0), axis=1))])
    return Lane(s, lane_xy, h)


def _add_side_streets(nodes: list[np.ndarray], edges: list[tuple[int, int]],
                      candidates: list[tuple[int, np.ndarray]], rng: np.random.Generator,
                      st: Streets) -> None:
    """Side streets from some corners (half of them, in the given direction) where they keep
    clear of every other street, so the drive passes junctions."""
    for i, direction in candidates:
        if rng.random() >= 0.5:
            continue
        length = float(rng.uniform(0.5, 1.0)) * st.spacing_m
        tip = nodes[i] + direction * length
        graph = RoadGraph(np.array(nodes), np.array(edges, np.int64), np.zeros(len(edges)))
        along = nodes[i] + direction * np.arange(15.0, length + 1e-9, 5.0)[:, None]
        if graph.segment_distance(along).min() >= 12.0:
            nodes.append(tip)
            edges.append((i, len(nodes) - 1))


def _finish(nodes: list[np.ndarray], edges: list[tuple[int, int]], driven: list[int],
            radii: list[float], closed: bool, streets: list[int], rng: np.random.Generator,
            st: Streets, lane_offset_m: float) -> Route:
    """The route shifted into a world whose corner sits 100 m beyond every street, driven
    `lane_offset_m` left of the middle of the right-hand lane."""
    pts = np.array(nodes)
    shift = 100.0 - pts.min(axis=0)
    pts = pts + shift
    widths = rng.uniform(*st.width_m, len(edges))
    roads = RoadGraph(pts, np.array(edges, np.int64), widths)
    right = 0.25 * float(np.median(widths)) - lane_offset_m
    lane = _lane(pts[driven], np.array(radii), closed, right)
    return Route(roads, closed, lane, pts[streets])


# --------------------------------------------------------------------------- routes
def turning_loop_m(st: Streets) -> float:
    """About how long an out-and-back's turning loop is (stems and ring, centre line)."""
    rho = 0.8 * st.spacing_m
    d = 1.6 * rho
    return 2 * np.sqrt(d * d - rho * rho) + (2 * np.pi - 2 * np.arccos(rho / d)) * rho


def out_and_back(length_m: float, st: Streets, rng: np.random.Generator,
                 lane_offset_m: float = 0.0) -> Route:
    """A winding road out, a turning loop, the same road back: `length_m` of lane driven."""
    lo_edge, hi_edge = 0.6 * st.spacing_m, 1.4 * st.spacing_m
    shortest = turning_loop_m(st) + 2 * lo_edge
    if length_m < shortest:
        raise ConfigError(f"--length-m {length_m:g} is too short for an out-and-back here: at "
                          f"least {np.ceil(shortest):.0f} m (its turning loop alone is "
                          f"{turning_loop_m(st):.0f} m)")
    out_m = (length_m - turning_loop_m(st)) / 2
    local_seed = int(rng.integers(2 ** 63))  # side streets and widths, the same for both builds
    # the road out: edges and bends drawn in turn, the last one or two fitted to the length
    lengths: list[float] = []
    while out_m - sum(lengths) > 2 * hi_edge:
        lengths.append(float(rng.uniform(lo_edge, hi_edge)))
    rest = out_m - sum(lengths)
    lengths += [rest / 2, rest / 2] if rest > hi_edge else [rest]
    bends = np.deg2rad(rng.uniform(-MAX_BEND_DEG, MAX_BEND_DEG, len(lengths)))
    limit = np.deg2rad(MAX_HEADING_DEG)

    def build(last: float) -> Route:
        edge = list(lengths[:-1]) + [last]
        heading, nodes = 0.0, [np.zeros(2)]
        for k, e in enumerate(edge):
            if k:
                heading = float(np.clip(heading + bends[k], -limit, limit))
            nodes.append(nodes[-1] + e * np.array([np.cos(heading), np.sin(heading)]))
        n_road = len(nodes)
        end = n_road - 1
        # the turning loop: a ring beyond the end, entered bearing right, driven anticlockwise
        rho = 0.8 * st.spacing_m
        d = 1.6 * rho
        ahead = np.array([np.cos(heading), np.sin(heading)])
        gamma = float(np.arccos(rho / d))
        ring = _arc_corners(nodes[end] + d * ahead, rho, heading + np.pi + gamma,
                            2 * np.pi - 2 * gamma, 0.3 * float(np.mean(st.width_m)))
        nodes += list(ring)
        ring_ids = list(range(n_road, len(nodes)))
        edges = [(i, i + 1) for i in range(end)]
        edges += [(end, ring_ids[0])] + list(zip(ring_ids[:-1], ring_ids[1:]))
        edges += [(ring_ids[-1], end)]
        out = list(range(n_road))
        driven = out + ring_ids + out[::-1]
        radii = ([0.0] + [CORNER_RADIUS_M] * (n_road - 1) + [rho] * len(ring_ids)
                 + [CORNER_RADIUS_M] * (n_road - 1) + [0.0])
        local = np.random.default_rng(local_seed)
        sides = []
        for i in range(1, end - 1):  # never near the turning loop
            along = _unit(nodes[i + 1] - nodes[i - 1])
            sides.append((i, np.array([-along[1], along[0]]) * local.choice([-1.0, 1.0])))
        _add_side_streets(nodes, edges, sides, local, st)
        return _finish(nodes, edges, driven, radii, False, out + ring_ids + [end], local, st,
                       lane_offset_m)

    first = build(lengths[-1])
    # moving the loop along the last edge lengthens the lane twice as much (out and back)
    return build(lengths[-1] + (length_m - first.lane.length_m) / 2)


def shortest_figure_eight_lap_m() -> float:
    """The lap whose lobes have the smallest radius allowed, `MIN_LOBE_RADIUS_M`."""
    a = np.deg2rad(CROSSING_DEG / 2)
    return MIN_LOBE_RADIUS_M * (4 / np.tan(a) + 2 * (np.pi + 2 * a))


def figure_eight(lap_m: float, st: Streets, rng: np.random.Generator,
                 lane_offset_m: float = 0.0) -> Route:
    """Two lobes (the right one clockwise, the left one anticlockwise) joined by two straight
    roads crossing at `CROSSING_DEG`; one lap is `lap_m` of lane, starting at the crossing."""
    a = np.deg2rad(CROSSING_DEG / 2)
    rho = lap_m / (4 / np.tan(a) + 2 * (np.pi + 2 * a))
    if rho < MIN_LOBE_RADIUS_M:
        raise ConfigError(f"a figure-eight lap of {lap_m:.0f} m is too short: at least "
                          f"{np.ceil(shortest_figure_eight_lap_m()):.0f} m (--length-m over "
                          "--laps)")
    c = rho / np.sin(a)
    right = _arc_corners(np.array([c, 0.0]), rho, np.pi / 2 + a, -(np.pi + 2 * a),
                         0.3 * float(np.mean(st.width_m)))
    left = right * np.array([-1.0, 1.0])  # the mirror image, so driven the other way round
    m = len(right)
    nodes = [np.zeros(2)] + list(right) + list(left)
    r_ids, l_ids = list(range(1, m + 1)), list(range(m + 1, 2 * m + 1))
    edges = [(0, r_ids[0])] + list(zip(r_ids[:-1], r_ids[1:])) + [(r_ids[-1], 0)]
    edges += [(0, l_ids[0])] + list(zip(l_ids[:-1], l_ids[1:])) + [(l_ids[-1], 0)]
    driven = [0] + r_ids + [0] + l_ids
    radii = [0.0] + [rho] * m + [0.0] + [rho] * m
    sides = [(i, _unit(nodes[i] - np.array([np.sign(nodes[i][0]) * c, 0.0])))
             for i in r_ids + l_ids]
    _add_side_streets(nodes, edges, sides, rng, st)
    return _finish(nodes, edges, driven, radii, True, driven + [0], rng, st, lane_offset_m)

"""Routes over the street graph and the poses a drive along them records.

Repeated drives of one route differ like real ones: each run keeps its own lane offset and
phase of submap positions, wobbles laterally and in heading, some runs go the opposite way (and
so sit in the other lane). In-session routes alternate 'new' stretches (never seen before) with
'revisit' stretches that follow an earlier stretch again after a time gap.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass

import numpy as np

from ualpr.data.synthetic.lidar import Pose
from ualpr.data.synthetic.world import RoadGraph


def _edge_lengths(roads: RoadGraph) -> np.ndarray:
    return np.linalg.norm(roads.nodes[roads.edges[:, 1]] - roads.nodes[roads.edges[:, 0]], axis=1)


def random_walk(
    roads: RoadGraph, rng: np.random.Generator, length_m: float, start: int | None = None,
    used: set[int] | None = None, avoid_nodes: set[int] | None = None,
) -> list[int]:
    """Node sequence of a drive of about `length_m`, preferring streets not driven yet (`used`,
    updated in place) and nodes outside `avoid_nodes`, turning back only at dead ends."""
    nb = roads.neighbours()
    lengths = _edge_lengths(roads)
    used = set() if used is None else used
    avoid_nodes = avoid_nodes or set()
    if start is None:
        centre = roads.nodes.mean(axis=0)
        near = np.argsort(np.linalg.norm(roads.nodes - centre, axis=1))[: max(3, len(nb) // 4)]
        start = int(rng.choice(near))
    seq = [start]
    total = 0.0
    prev = -1
    while total < length_m:
        v = seq[-1]
        options = [(w, e) for w, e in nb[v] if w != prev] or nb[v]
        weights = np.array([(0.03 if e in used else 1.0) * (0.2 if w in avoid_nodes else 1.0)
                            for w, e in options])
        w, e = options[int(rng.choice(len(options), p=weights / weights.sum()))]
        used.add(e)
        total += float(lengths[e])
        prev = v
        seq.append(w)
    return seq


def shortest_path(roads: RoadGraph, start: int, goals: set[int]) -> list[int]:
    """Dijkstra from `start` to the nearest node of `goals` (the node sequence, both ends)."""
    nb = roads.neighbours()
    lengths = _edge_lengths(roads)
    dist = {start: 0.0}
    back: dict[int, int] = {}
    heap = [(0.0, start)]
    while heap:
        d, v = heapq.heappop(heap)
        if v in goals:
            path = [v]
            while path[-1] != start:
                path.append(back[path[-1]])
            return path[::-1]
        if d > dist.get(v, np.inf):
            continue
        for w, e in nb[v]:
            nd = d + float(lengths[e])
            if nd < dist.get(w, np.inf):
                dist[w], back[w] = nd, v
                heapq.heappush(heap, (nd, w))
    return [start]


def insession_route(
    roads: RoadGraph, rng: np.random.Generator, pattern: list[str], segment_m: float,
    reverse_share: float = 0.5,
) -> tuple[list[int], list[str]]:
    """Node sequence following `pattern` ('new' / 'revisit' stretches of about `segment_m`)
    and, per edge of the sequence, the kind of stretch it belongs to ('link' for connections).

    A revisit drives a whole earlier 'new' stretch again: the oldest one not yet revisited
    that is not the stretch just driven (whose end would be too recent to count), entered at
    its start to drive it the same way or at its end to drive it in reverse. Exactly
    round(`reverse_share` x number of revisits) of the revisits, chosen at random, are reversed.
    """
    used: set[int] = set()
    seq: list[int] = []
    kinds: list[str] = []
    stretches: list[list[int]] = []  # the 'new' walks, in driving order
    revisited: set[int] = set()
    num_revisits = sum(1 for part in pattern[1:] if part == "revisit")
    num_reversed = int(round(reverse_share * num_revisits))
    reversed_at = set(rng.choice(num_revisits, size=num_reversed, replace=False).tolist()) \
        if num_revisits else set()
    revisit_index = 0
    for k, part in enumerate(pattern):
        start = seq[-1] if seq else None
        eligible = [i for i in range(len(stretches))
                    if not (i == len(stretches) - 1 and pattern[k - 1] == "new")]
        if part == "revisit" and eligible:
            fresh = [i for i in eligible if i not in revisited]
            target = fresh[0] if fresh else int(rng.choice(eligible))
            revisited.add(target)
            stretch = stretches[target]
            order = stretch[::-1] if revisit_index in reversed_at else stretch
            revisit_index += 1
            link = shortest_path(roads, seq[-1], {order[0]})
            seq += link[1:]
            kinds += ["link"] * (len(link) - 1)
            nodes = roads.nodes
            total, j = 0.0, 1
            while j < len(order) and total < segment_m:
                total += float(np.linalg.norm(nodes[order[j]] - nodes[order[j - 1]]))
                seq.append(order[j])
                kinds.append("revisit")
                j += 1
        else:
            walk = random_walk(roads, rng, segment_m, start=start, used=used,
                               avoid_nodes=set(seq))
            stretches.append(walk)
            seq += walk if not seq else walk[1:]
            kinds += ["new"] * (len(walk) - 1)
    return seq, kinds


def smooth_polyline(points: np.ndarray, iterations: int = 2) -> np.ndarray:
    """Chaikin corner cutting: drives round corners instead of turning on the spot."""
    p = np.asarray(points, np.float64)
    for _ in range(iterations):
        if len(p) < 3:
            break
        q = 0.75 * p[:-1] + 0.25 * p[1:]
        r = 0.25 * p[:-1] + 0.75 * p[1:]
        p = np.concatenate([p[:1], np.column_stack([q, r]).reshape(-1, 2), p[-1:]])
    return p


def polyline_from_nodes(roads: RoadGraph, seq: list[int]) -> np.ndarray:
    keep = [seq[0]] + [b for a, b in zip(seq[:-1], seq[1:]) if b != a]
    return smooth_polyline(roads.nodes[keep])


def arclength(polyline: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(polyline, axis=0), axis=1))])


@dataclass(frozen=True)
class DriveStyle:
    """How one drive deviates from the ideal route."""

    lane_offset_m: float  # right of the street centre line, along the direction of travel
    lateral_noise_m: float = 0.4
    heading_noise_deg: float = 2.0
    tilt_deg: float = 0.6
    speed_mps: float = 8.0


def sample_poses(
    polyline: np.ndarray, stations: np.ndarray, style: DriveStyle, rng: np.random.Generator,
) -> list[Pose]:
    """Poses at arclengths `stations` along the route, offset into the driving lane."""
    s = arclength(polyline)
    x = np.interp(stations, s, polyline[:, 0])
    y = np.interp(stations, s, polyline[:, 1])
    ahead = np.minimum(stations + 2.0, s[-1])
    behind = np.maximum(stations - 2.0, 0.0)
    tx = np.interp(ahead, s, polyline[:, 0]) - np.interp(behind, s, polyline[:, 0])
    ty = np.interp(ahead, s, polyline[:, 1]) - np.interp(behind, s, polyline[:, 1])
    yaw = np.arctan2(ty, tx)
    lateral = style.lane_offset_m + rng.normal(0, style.lateral_noise_m, len(stations))
    x = x + np.sin(yaw) * lateral  # right of travel = (sin, -cos)
    y = y - np.cos(yaw) * lateral
    yaw = yaw + np.deg2rad(rng.normal(0, style.heading_noise_deg, len(stations)))
    tilt = np.clip(rng.normal(0, style.tilt_deg, (len(stations), 2)), -2.5, 2.5)
    return [Pose(float(a), float(b), float(c), float(np.deg2rad(p)), float(np.deg2rad(r)))
            for a, b, c, (p, r) in zip(x, y, yaw, tilt)]


def stations_along(length_m: float, spacing_m: float, rng: np.random.Generator) -> np.ndarray:
    """Submap positions every `spacing_m` with a random phase and a little jitter."""
    st = np.arange(rng.uniform(0, spacing_m), length_m, spacing_m)
    st = st + rng.uniform(-0.1, 0.1, len(st)) * spacing_m
    return np.clip(st, 0, length_m)

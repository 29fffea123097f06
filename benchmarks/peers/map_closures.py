"""MapClosures (PRBonn: density maps of local maps, ORB features, 2D RANSAC) as a peer of
ualpr's loop closure, run the way its own pipeline (`map_closure_pipeline`) runs it, so the
comparison measures the method and not a re-tuning of it.

- Odometry: KISS-ICP with the configuration MapClosures' pipeline ships (KISS-ICP's defaults,
  voxel 1 m, range 100 m) on the recording's raw scans (x, y, z as stored, no per-point times,
  what its generic reader gives); its poses, never the recording's.
- Local maps: its pipeline's: the deskewed scans in a 0.5 m voxel map in the frame of the map's
  first scan, closed when the odometry is more than 100 m from that scan (and at the last
  scan); the next map starts at the closing scan and carries over the points within 100 m.
- Closures: `MapClosures.get_closures` with its shipped `MapClosuresConfig` on each closed map;
  its score is the number of RANSAC inliers (its pipeline keeps closures above
  `inliers_threshold`, 5).
- Scans (`scan_answers`): a closure between a reference and a query local map speaks for the
  scans each map holds (its own and the previous map's, whose points it carries over). Each
  held query scan is placed in the reference map by MapClosures' own estimates (its odometry
  within the query map, then the closure's relative pose); its answer is the held reference
  scan nearest there among those its in-session database allows, when that scan lies within
  the revisit radius by the same estimates. A scan answered by several closures keeps the one
  with the most inliers, whose count is its confidence; a scan no closure answers has no answer
  (it lowers recall, never precision).

This is the only module that imports `map_closures` or `kiss_icp` (the optional `peers` extra),
and only when a run starts; without them `run_map_closures` raises with the install line.
"""

from __future__ import annotations

import importlib.util
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from ualpr.data.raw import Recording
from ualpr.data.sets import insession_database_sizes, revisits
from ualpr.errors import UalprError
from ualpr.evaluation.metrics import auroc, closure_ap, max_f1, recall_at_precision
from ualpr.localize.verified import relative_pose_error

INSTALL = "pip install 'ualpr[peers]'  (map-closures and kiss-icp)"
# What MapClosures' pipeline (map_closures/pipeline.py) sets on KISS-ICP's defaults.
KISS_VOXEL_M, KISS_MAX_RANGE_M = 1.0, 100.0


def available() -> bool:
    """Whether the `peers` extra is installed."""
    return all(importlib.util.find_spec(m) is not None for m in ("map_closures", "kiss_icp"))


@dataclass(frozen=True)
class LocalMap:
    """A local map: the scans it integrated, `start` (its frame: that scan's odometry pose) up
    to `stop` (exclusive); consecutive maps share their boundary scan."""

    start: int
    stop: int


@dataclass(frozen=True)
class Closure:
    """A closure between two local maps (ids: their order): the older `reference` and the
    `query` it was found for, the RANSAC inliers and the relative pose T_query_from_reference
    (p_query_map = pose @ p_reference_map)."""

    reference: int
    query: int
    inliers: int
    pose: np.ndarray


@dataclass
class PeerRun:
    """What MapClosures made of a recording: its odometry, local maps and closures, and the
    wall time of every scan (reading it, odometry, map building and, at a map's closing scan,
    the closure query)."""

    odometry: np.ndarray  # (n, 4, 4) KISS-ICP poses
    maps: list[LocalMap]
    closures: list[Closure]
    scan_seconds: np.ndarray
    config: dict[str, Any]

    def held(self, m: int) -> range:
        """The scans whose points local map `m` holds: its own and the previous map's."""
        return range(self.maps[max(m - 1, 0)].start, self.maps[m].stop)


def _modules() -> tuple[Any, ...]:
    try:
        from kiss_icp.config import KISSConfig
        from kiss_icp.kiss_icp import KissICP
        from map_closures.config import MapClosuresConfig
        from map_closures.map_closures import MapClosures
        from map_closures.voxel_map import VoxelMap
    except ImportError as e:
        raise UalprError(f"the MapClosures peer needs the `peers` extra: {INSTALL}") from e
    return KISSConfig, KissICP, MapClosuresConfig, MapClosures, VoxelMap


def run_map_closures(recording: Recording) -> PeerRun:
    """MapClosures' pipeline over `recording`, scan by scan, timed (see the module's text)."""
    kiss_config_type, kiss_icp, closures_config_type, map_closures, voxel_map = _modules()
    config = closures_config_type()
    kiss = kiss_config_type()
    kiss.mapping.voxel_size, kiss.data.max_range = KISS_VOXEL_M, KISS_MAX_RANGE_M
    odometry, closer = kiss_icp(kiss), map_closures(config)
    local = voxel_map(voxel_size=config.density_map_resolution, max_distance=kiss.data.max_range)
    n = len(recording)
    poses, seconds = np.zeros((n, 4, 4)), np.zeros(n)
    maps: list[LocalMap] = []
    closures: list[Closure] = []
    map_pose, start = np.eye(4), 0
    no_times = np.zeros(0)
    for i in range(n):
        t = time.perf_counter()
        scan = recording.load(recording.paths[i])[:, :3].astype(np.float64)
        frame, _ = odometry.register_frame(scan, no_times)
        poses[i] = odometry.last_pose
        frame_to_map = np.linalg.inv(map_pose) @ poses[i]
        local.integrate_frame(frame, frame_to_map)
        if np.linalg.norm(frame_to_map[:3, 3]) > kiss.data.max_range or i == n - 1:
            m = len(maps)
            for c in closer.get_closures(m, local.point_cloud()):
                closures.append(Closure(int(c.source_id), int(c.target_id),
                                        int(c.number_of_inliers), np.array(c.pose, np.float64)))
            maps.append(LocalMap(start, i + 1))
            local.remove_far_away_points(frame_to_map[:3, 3])
            kept = local.point_cloud()
            local.clear()
            local.integrate_frame(kept, np.linalg.inv(poses[i]) @ map_pose)
            map_pose, start = poses[i].copy(), i
        seconds[i] = time.perf_counter() - t
    shipped = {"map_closures": config.model_dump(),
               "kiss_icp": {"voxel_size_m": kiss.mapping.voxel_size,
                            "max_range_m": kiss.data.max_range, "deskew": kiss.data.deskew}}
    return PeerRun(poses, maps, closures, seconds, shipped)


def scan_answers(run: PeerRun, recording: Recording, exclude_s: float,
                 radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Per scan, its answer (a scan index, -1: none) and that answer's inliers (0: none), from
    the closures by MapClosures' own estimates (the module's text says how)."""
    n = len(recording)
    sizes = insession_database_sizes(recording.timestamps, exclude_s)
    top, inliers = np.full(n, -1, np.int64), np.zeros(n, np.int64)
    inverse = np.linalg.inv(run.odometry)
    # best closure first: a scan keeps the first answer it gets (ties: the order found)
    for c in sorted(run.closures, key=lambda c: -c.inliers):
        queries = np.array(run.held(c.query))
        references = np.array(run.held(c.reference))
        in_query = (inverse[run.maps[c.query].start] @ run.odometry[queries])[:, :3, 3]
        r_from_q = np.linalg.inv(c.pose)
        placed = in_query @ r_from_q[:3, :3].T + r_from_q[:3, 3]
        in_reference = (inverse[run.maps[c.reference].start] @ run.odometry[references])[:, :3, 3]
        distance = np.linalg.norm(placed[:, None] - in_reference[None], axis=2)
        for row, q in enumerate(queries):
            allowed = references < sizes[q]
            if top[q] >= 0 or not allowed.any():
                continue
            d = np.where(allowed, distance[row], np.inf)
            best = int(np.argmin(d))
            if d[best] <= radius_m:
                top[q], inliers[q] = references[best], c.inliers
    return top, inliers


def scan_metrics(run: PeerRun, recording: Recording, exclude_s: float,
                 radius_m: float) -> dict[str, Any]:
    """The in-session protocol's detection metrics (%) of the scans' answers: the queries and
    revisits are the protocol's, a top-1 is right within `radius_m` by the recording's poses,
    U = -inliers; unanswered queries are wrong and rank after every answer (any threshold that
    accepts them accepts every answer too, so recall at 100% precision, F1 and AP are those of
    the answers; R@1 counts them as misses). AuROC: over the answered queries."""
    top, inliers = scan_answers(run, recording, exclude_s, radius_m)
    sizes = insession_database_sizes(recording.timestamps, exclude_s)
    xy = recording.positions()
    queries = np.flatnonzero(sizes > 0)
    has_match = revisits(xy, sizes, radius_m)[queries]
    answered = top[queries] >= 0
    gap = xy[top[queries].clip(min=0)] - xy[queries]
    correct = answered & (np.hypot(gap[:, 0], gap[:, 1]) <= radius_m)
    scores = inliers[queries].astype(np.float64)
    unanswered_u = -(scores[answered].min() if answered.any() else 0.0) + 1.0
    u = np.where(answered, -scores, unanswered_u)
    args = (correct, has_match, u)
    nan = math.nan
    return {"queries": len(queries), "revisits": int(has_match.sum()),
            "answered": int(answered.sum()),
            "recall@1": 100.0 * float(correct[has_match].mean()) if has_match.any() else nan,
            "auroc": auroc(correct[answered], u[answered]) if answered.any() else nan,
            "recall@100%precision": recall_at_precision(*args),
            "recall@99%precision": recall_at_precision(*args, target=99.0),
            "recall@95%precision": recall_at_precision(*args, target=95.0),
            "max_f1": max_f1(*args), "closure_ap": closure_ap(*args)}


def own_unit(run: PeerRun, recording: Recording, exclude_s: float,
             radius_m: float) -> dict[str, Any]:
    """MapClosures in its own unit, closures between local maps, judged by the recording's
    poses: a closure is right when its relative pose is within `radius_m` of the true one
    (between the two maps' first scans); `accepted` ones pass its pipeline's
    `inliers_threshold`. `place_pairs`: pairs of local maps whose own scans come within
    `radius_m` of each other more than `exclude_s` apart (the in-session revisit, map to map);
    `found_pairs`: those with a right accepted closure. The odometry: its error over each local
    map (first to last scan) against the poses, as % of the distance driven there."""
    threshold = run.config["map_closures"]["inliers_threshold"]
    gt = recording.poses
    closures = []
    for c in run.closures:
        truth = np.linalg.inv(gt[run.maps[c.query].start]) @ gt[run.maps[c.reference].start]
        t, r = relative_pose_error(c.pose, truth)
        closures.append({"reference": c.reference, "query": c.query, "inliers": c.inliers,
                         "accepted": c.inliers > threshold, "right": t <= radius_m,
                         "translation_error_m": t, "rotation_error_deg": r})
    xy, times = recording.positions(), recording.timestamps
    place_pairs = set()
    for q, mq in enumerate(run.maps):
        for r in range(q):
            mr = run.maps[r]
            gap = xy[mq.start:mq.stop, None] - xy[None, mr.start:mr.stop]
            d = np.hypot(gap[..., 0], gap[..., 1])
            dt = times[mq.start:mq.stop, None] - times[None, mr.start:mr.stop]
            if ((d <= radius_m) & (dt > exclude_s)).any():
                place_pairs.add((r, q))
    accepted = [c for c in closures if c["accepted"]]
    right = [c for c in accepted if c["right"]]
    found = {(c["reference"], c["query"]) for c in right}
    drift = []
    for m in run.maps:
        a, b = m.start, m.stop - 1
        est = np.linalg.inv(run.odometry[a]) @ run.odometry[b]
        true = np.linalg.inv(gt[a]) @ gt[b]
        driven = float(np.sum(np.linalg.norm(np.diff(gt[a:b + 1, :3, 3], axis=0), axis=1)))
        if driven > 0:
            drift.append(100.0 * relative_pose_error(est, true)[0] / driven)
    return {"local_maps": len(run.maps),
            "scans_per_map_median": float(np.median([m.stop - m.start for m in run.maps])),
            "candidates": len(closures), "candidates_right": sum(c["right"] for c in closures),
            "accepted": len(accepted), "accepted_right": len(right),
            "inliers_threshold": threshold, "place_pairs": len(place_pairs),
            "found_pairs": len(found & place_pairs),
            "accepted_translation_error_median_m": (
                float(np.median([c["translation_error_m"] for c in right])) if right else None),
            "accepted_rotation_error_median_deg": (
                float(np.median([c["rotation_error_deg"] for c in right])) if right else None),
            "odometry_error_per_map_median_percent": float(np.median(drift)) if drift else None,
            "closures": closures}

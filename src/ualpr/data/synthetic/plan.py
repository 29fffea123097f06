"""Where every generated drive goes: worlds, routes and the poses of every submap.

Planning is cheap and deterministic (every random choice comes from a `SeedSequence` addressed
by (seed, environment, run, submap)), so each worker process of `ualpr generate` may redo it,
and `ualpr benchmark` knows which sets a worlds config will produce before generating any.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field
from datetime import datetime, timedelta, timezone

import numpy as np

from ualpr.data.formats import Locations
from ualpr.data.synthetic import trajectories as traj
from ualpr.data.synthetic.config import EnvironmentSpec, WorldsConfig
from ualpr.data.synthetic.lidar import Pose
from ualpr.data.synthetic.styles import build_world
from ualpr.data.synthetic.world import World
from ualpr.errors import ConfigError

_EPOCH = datetime(2021, 3, 1, 7, 0, tzinfo=timezone.utc)


# --------------------------------------------------------------------------- seeds
def env_key(name: str) -> int:
    return zlib.crc32(name.encode())


def seed_for(seed: int, *keys: int) -> np.random.SeedSequence:
    """The seed of one thing (environment, run, submap) addressed by its keys, independent of the
    order in which things are generated (the SeedSequence `spawn_key` mechanism, addressed)."""
    return np.random.SeedSequence(seed, spawn_key=tuple(int(k) for k in keys))


# --------------------------------------------------------------------------- plan
@dataclass
class RunPlan:
    """One drive: where its files go and the poses of its submaps."""

    env: str
    folder: str  # relative to DIR: "<env>/<run>" or "<env>_<NN>"
    submap_dir: str
    csv_name: str
    suffix: str  # ".bin" (PointNetVLAD scale) or ".npy" (MulRan scale)
    clock_hz: float
    seed_keys: tuple[int, ...]
    route: np.ndarray
    conditions: dict
    timestamps: list[int] = field(default_factory=list)
    poses: list[Pose] = field(default_factory=list)

    def path(self, i: int) -> str:
        return f"{self.folder}/{self.submap_dir}/{self.timestamps[i]}{self.suffix}"

    def locations(self, world: World) -> Locations:
        north0, east0 = world.utm_origin
        return Locations(
            np.array(self.timestamps, np.int64),
            np.array([north0 + p.y for p in self.poses], np.float64),
            np.array([east0 + p.x for p in self.poses], np.float64),
        )


@dataclass
class EnvPlan:
    spec: EnvironmentSpec
    world: World
    train_runs: list[RunPlan] = field(default_factory=list)
    test_runs: list[RunPlan] = field(default_factory=list)
    train_sequences: list[RunPlan] = field(default_factory=list)
    test_sequences: list[RunPlan] = field(default_factory=list)
    test_regions: list[tuple[float, float, float, float]] = field(default_factory=list)
    routes: dict[str, np.ndarray] = field(default_factory=dict)

    def runs(self) -> list[RunPlan]:
        return self.train_runs + self.test_runs + self.train_sequences + self.test_sequences


def _conditions(config: WorldsConfig, rng: np.random.Generator) -> dict:
    v = config.variation
    names = sorted(v.weather)
    probs = np.array([v.weather[n] for n in names], np.float64)
    weather = names[int(rng.choice(len(names), p=probs / probs.sum()))] if probs.sum() else "clear"
    foliage = float(rng.uniform(*v.foliage_scale))
    return {
        "weather": weather,
        "foliage_scale": round(foliage, 4),
        "foliage_porosity": 0.6 if foliage < 0.75 else 0.3,  # bare branches let rays through
        "construction_per_km": v.construction_per_km,
        "speed_mps": round(float(rng.uniform(*v.speed_mps)), 3),
        "lane_offset_m": round(float(rng.normal(0, v.lane_offset_sd_m)), 3),
    }


def _drive(config: WorldsConfig, world: World, cond: dict) -> traj.DriveStyle:
    v = config.variation
    lane = 0.25 * float(np.median(world.roads.widths))  # middle of the right-hand lane
    return traj.DriveStyle(lane + cond["lane_offset_m"], v.lateral_noise_m, v.heading_noise_deg,
                           v.tilt_deg, cond["speed_mps"])


def _start_time(seed: int, env_key: int, index: int) -> datetime:
    rng = np.random.default_rng(seed_for(seed, env_key, 9, index))
    day = index * 11 + int(rng.integers(0, 9))
    return _EPOCH + timedelta(days=day, hours=int(rng.integers(0, 11)),
                              minutes=int(rng.integers(0, 60)), seconds=int(rng.integers(0, 60)))


def _in_regions(x: np.ndarray, y: np.ndarray, regions: list, grow: float = 0.0) -> np.ndarray:
    inside = np.zeros(len(x), bool)
    for x0, y0, x1, y1 in regions:
        inside |= (x >= x0 - grow) & (x <= x1 + grow) & (y >= y0 - grow) & (y <= y1 + grow)
    return inside


def plan_environment(config: WorldsConfig, spec: EnvironmentSpec) -> EnvPlan:
    """The world, its routes and every run's submap poses; cheap, so each process may redo it."""
    ek = env_key(spec.name)
    world = build_world(spec.name, spec.style, seed_for(config.seed, ek, 0), spec.size_m)
    plan = EnvPlan(spec, world)
    if spec.cross_run is not None:
        _plan_cross_run(config, plan, ek)
    if spec.insession is not None:
        _plan_insession(config, plan, ek)
    return plan


def _plan_cross_run(config: WorldsConfig, plan: EnvPlan, ek: int) -> None:
    cr = plan.spec.cross_run
    assert cr is not None
    world = plan.world
    rng = np.random.default_rng(seed_for(config.seed, ek, 1))
    seq = traj.random_walk(world.roads, rng, cr.route_m)
    route = traj.polyline_from_nodes(world.roads, seq)
    plan.routes["cross_run"] = route
    s = traj.arclength(route)
    # test regions: squares centred on evenly spread stretches of the route (Oxford-like)
    half = cr.test_region_m / 2
    for k in range(cr.test_regions):
        at = (k + 0.5) / cr.test_regions * s[-1] + rng.uniform(-0.1, 0.1) * s[-1] / cr.test_regions
        cx, cy = np.interp(at, s, route[:, 0]), np.interp(at, s, route[:, 1])
        plan.test_regions.append((float(cx - half), float(cy - half), float(cx + half),
                                  float(cy + half)))
    reversed_runs = set(rng.choice(np.arange(1, cr.runs), size=cr.reverse_runs, replace=False)
                        .tolist()) if cr.reverse_runs else set()
    for r in range(cr.runs):
        rr = np.random.default_rng(seed_for(config.seed, ek, 1, r))
        cond = _conditions(config, rr)
        cond["reversed"] = r in reversed_runs
        path = route[::-1] if cond["reversed"] else route
        drive = _drive(config, world, cond)
        start = _start_time(config.seed, ek, r)
        run_name = start.strftime("%Y-%m-%d-%H-%M-%S")
        t0_us = int(start.timestamp()) * 1_000_000
        for kind, spacing in (("train", cr.train_spacing_m), ("test", cr.test_spacing_m)):
            ks = 0 if kind == "train" else 1
            srng = np.random.default_rng(seed_for(config.seed, ek, 1, r, 10 + ks))
            st = traj.stations_along(s[-1], spacing, srng)
            poses = traj.sample_poses(path, st, drive, srng)
            x = np.array([p.x for p in poses])
            y = np.array([p.y for p in poses])
            if kind == "test":
                keep = _in_regions(x, y, plan.test_regions)
            else:
                keep = ~_in_regions(x, y, plan.test_regions, grow=cr.buffer_m)
            sub = "pointcloud_20m" if kind == "test" else "pointcloud_20m_10overlap"
            rp = RunPlan(plan.spec.name, f"{plan.spec.name}/{run_name}", sub,
                         f"pointcloud_locations_{sub.removeprefix('pointcloud_')}.csv", ".bin",
                         1e6, (ek, 1, r, ks), path, cond)
            times = t0_us + np.round(st / cond["speed_mps"] * 1e6).astype(np.int64)
            rp.timestamps = [int(t) for t, k in zip(times, keep) if k]
            rp.poses = [p for p, k in zip(poses, keep) if k]
            if not rp.poses and r == 0:
                where = "inside" if kind == "test" else "outside (by buffer_m)"
                raise ConfigError(
                    f"environment {plan.spec.name!r}: no {kind} submaps {where} the test "
                    "regions; change route_m, test_region_m, test_regions or buffer_m")
            (plan.train_runs if kind == "train" else plan.test_runs).append(rp)


def _plan_insession(config: WorldsConfig, plan: EnvPlan, ek: int) -> None:
    ins = plan.spec.insession
    assert ins is not None
    world = plan.world
    total = ins.train_sequences + ins.test_sequences
    for k in range(total):
        rng = np.random.default_rng(seed_for(config.seed, ek, 2, k))
        seq, _ = traj.insession_route(world.roads, rng, list(ins.pattern), ins.segment_m,
                                      ins.reverse_share)
        route = traj.polyline_from_nodes(world.roads, seq)
        cond = _conditions(config, rng)
        cond["reversed"] = False
        drive = _drive(config, world, cond)
        s = traj.arclength(route)
        st = traj.stations_along(s[-1], ins.spacing_m, rng)
        poses = traj.sample_poses(route, st, drive, rng)
        start = _start_time(config.seed, ek, 100 + k)
        t0_ns = int(start.timestamp()) * 1_000_000_000
        name = f"{plan.spec.name}_{k + 1:02d}"
        rp = RunPlan(plan.spec.name, name, "Ouster", "scan_positions.csv", ".npy", 1e9,
                     (ek, 2, k), route, cond)
        rp.timestamps = [int(t) for t in t0_ns + np.round(st / cond["speed_mps"] * 1e9)
                         .astype(np.int64)]
        rp.poses = poses
        plan.routes[name] = route
        (plan.train_sequences if k < ins.train_sequences else plan.test_sequences).append(rp)

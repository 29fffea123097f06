"""`ualpr generate`: procedural worlds written as Oxford / MulRan style benchmark folders.

Layout (see docs/worlds.md):

    DIR/<env>/<run>/pointcloud_20m/<µs>.bin             evaluation submaps (test regions only)
    DIR/<env>/<run>/pointcloud_locations_20m.csv
    DIR/<env>/<run>/pointcloud_20m_10overlap/<µs>.bin   training submaps (outside test regions)
    DIR/<env>/<run>/pointcloud_locations_20m_10overlap.csv
    DIR/<env>_evaluation_{database,query}.pickle        cross-run set (25 m)
    DIR/training_queries_<env>.pickle                   MinkLoc3D tuples (10 m / 50 m)
    DIR/<env>_<NN>/Ouster/<ns>.npy + scan_positions.csv in-session sequences
    DIR/<env>_<NN>_evaluation_database.pickle           in-session set (test sequences)
    DIR/training_queries_<env>_insession.pickle         tuples of training sequences (10 m / 20 m)
    DIR/benchmark.json                                  what was generated

Every random choice comes from a `SeedSequence` addressed by (seed, environment, run, submap), so
outputs do not depend on the number of workers or on what was generated before a resume. Each
submap is written atomically and skipped when present; CSVs and pickles are written last.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import datetime, timedelta, timezone
from pathlib import Path

import numpy as np

from ualpr.data import build
from ualpr.data.formats import (
    Locations,
    write_locations_csv,
    write_mulran_npy,
    write_pointnetvlad_bin,
    write_training_pickle,
)
from ualpr.data.preprocess import (
    SubmapConfig,
    make_submap,
    normalise_mulran,
    normalise_pointnetvlad,
)
from ualpr.data.synthetic import trajectories as traj
from ualpr.data.synthetic.config import EnvironmentSpec, WorldsConfig
from ualpr.data.synthetic.lidar import Lidar, LidarConfig, Pose, Scene, Weather
from ualpr.data.synthetic.styles import build_world
from ualpr.data.synthetic.world import World
from ualpr.errors import ConfigError
from ualpr.fileio import remove_stale_temps, write_text_atomic

WEATHER = {
    "clear": Weather(),
    "rain": Weather(range_noise_scale=3.0, dropout_scale=2.5),
    "fog": Weather(range_noise_scale=1.5, dropout_scale=4.0, max_range_m=45.0),
}
_EPOCH = datetime(2021, 3, 1, 7, 0, tzinfo=timezone.utc)


# --------------------------------------------------------------------------- seeds
def _key(name: str) -> int:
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
    ek = _key(spec.name)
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


# --------------------------------------------------------------------------- submaps
def lidar_config(config: WorldsConfig) -> LidarConfig:
    s = config.sensor
    return LidarConfig(s.beams, tuple(s.vfov_deg), s.columns, s.max_range_m, s.min_range_m,
                       s.mount_height_m, s.range_noise_m, s.dropout, s.dropout_far)


def submap_config(config: WorldsConfig) -> SubmapConfig:
    s = config.submap
    return SubmapConfig(s.min_range_m, s.max_range_m, s.crop_m, s.ground, s.ground_threshold_m,
                        config.sensor.mount_height_m)


def render_submap(
    lidar: Lidar, scene: Scene, pose: Pose, weather: Weather, rng: np.random.Generator,
    cfg: SubmapConfig, mulran: bool,
) -> np.ndarray:
    """One scan turned into a submap array, ready to write (4096 x 3 or 4096 x 4)."""
    points, refl = lidar.scan(scene, pose, rng, weather,
                              max_range_m=min(cfg.crop_m, cfg.max_range_m) + 0.5)
    sub = make_submap(np.column_stack([points, refl]), rng, cfg)
    if mulran:
        return normalise_mulran(sub)  # MulRan scans stay in the sensor frame
    # PointNetVLAD submaps (Oxford, NUS) are stored in the map's orientation, not the sensor's:
    # rotate by the heading so that x points east and y north before centring.
    c, s = np.cos(pose.yaw), np.sin(pose.yaw)
    xyz = sub[:, :3] @ np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    return normalise_pointnetvlad(xyz)


class _Worker:
    """Per-process cache of plans and run scenes (rebuilt deterministically from the config)."""

    def __init__(self, config: WorldsConfig, out: Path) -> None:
        self.config, self.out = config, out
        self.lidar = Lidar(lidar_config(config))
        self.cfg = submap_config(config)
        self.plans: dict[str, EnvPlan] = {}
        self.scenes: dict[tuple, Scene] = {}

    def scene(self, plan: EnvPlan, run: RunPlan) -> Scene:
        key = run.seed_keys[:3]  # train and test submaps of one run share the run's scene
        if key not in self.scenes:
            if len(self.scenes) > 4:
                self.scenes.clear()
            rng = np.random.default_rng(seed_for(self.config.seed, *key, 99))
            c = run.conditions
            self.scenes[key] = plan.world.run_scene(
                run.route, rng, c["foliage_scale"], c["foliage_porosity"],
                c["construction_per_km"] / 10.0)
        return self.scenes[key]

    def run_task(self, task: tuple[str, str, str, list[int]]) -> int:
        env, folder, submap_dir, indices = task
        if env not in self.plans:
            spec = next(e for e in self.config.environments if e.name == env)
            self.plans[env] = plan_environment(self.config, spec)
        plan = self.plans[env]
        run = next(r for r in plan.runs() if r.folder == folder and r.submap_dir == submap_dir)
        scene = self.scene(plan, run)
        weather = WEATHER[run.conditions["weather"]]
        for i in indices:
            rng = np.random.default_rng(seed_for(self.config.seed, *run.seed_keys, i))
            arr = render_submap(self.lidar, scene, run.poses[i], weather, rng, self.cfg,
                                run.suffix == ".npy")
            path = self.out / run.path(i)
            if run.suffix == ".npy":
                write_mulran_npy(path, arr)
            else:
                write_pointnetvlad_bin(path, arr)
        return len(indices)


_WORKER: _Worker | None = None


def _init_worker(config: WorldsConfig, out: Path) -> None:
    global _WORKER
    _WORKER = _Worker(config, out)


def _run_task(task: tuple[str, str, str, list[int]]) -> int:
    assert _WORKER is not None
    return _WORKER.run_task(task)


def _missing_tasks(plans: list[EnvPlan], out: Path, chunk: int) -> Iterator[tuple]:
    for plan in plans:
        for run in plan.runs():
            todo = [i for i in range(len(run.poses)) if not (out / run.path(i)).is_file()]
            for k in range(0, len(todo), chunk):
                yield (plan.spec.name, run.folder, run.submap_dir, todo[k:k + chunk])


# --------------------------------------------------------------------------- orchestration
def generate(
    config: WorldsConfig, out: str | Path, workers: int = 2, progress: bool = True,
    preview: bool = False,
) -> dict:
    """Generate (or resume) every environment of `config` into `out`; returns benchmark.json."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(out)  # whatever a killed run was writing: submaps, CSVs, pickles, PNGs
    plans = [plan_environment(config, spec) for spec in config.environments]
    tasks = list(_missing_tasks(plans, out, chunk=16))
    total = sum(len(t[3]) for t in tasks)
    from tqdm import tqdm

    with tqdm(total=total, unit="submap", desc="generate", disable=not progress,
              dynamic_ncols=True) as bar:
        if workers <= 1 or len(tasks) <= 1:
            worker = _Worker(config, out)
            for t in tasks:
                bar.update(worker.run_task(t))
        else:
            method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
            ctx = mp.get_context(method)
            with ctx.Pool(workers, initializer=_init_worker, initargs=(config, out)) as pool:
                try:
                    for n in pool.imap_unordered(_run_task, tasks):
                        bar.update(n)
                except BaseException:
                    pool.terminate()
                    raise
    summary = write_sets(config, plans, out)
    if preview:
        from ualpr.data.synthetic.preview import write_previews

        summary["previews"] = write_previews(plans, out)
    return summary


def write_sets(config: WorldsConfig, plans: list[EnvPlan], out: Path) -> dict:
    """CSVs, then pickles (via `ualpr.data.build`), then benchmark.json: the last writes."""
    sets: list[dict] = []
    envs: list[dict] = []
    for plan in plans:
        for run in plan.runs():
            if run.poses:
                write_locations_csv(out / run.folder / run.csv_name, run.locations(plan.world))
        name = plan.spec.name
        cr, ins = plan.spec.cross_run, plan.spec.insession
        if cr is not None:
            test = [r for r in plan.test_runs if r.poses]
            runs = [build.read_run_folder(out, r.folder, r.submap_dir, r.csv_name, r.suffix,
                                          r.clock_hz) for r in test]
            s = build.build_cross_run_set(name, out, runs, positive_m=cr.positive_m)
            db, q = build.write_cross_run_set(s, out)
            evaluated = sum(1 for run in s.positives for p in run if any(len(v) for v in
                                                                         p.values()))
            sets.append({"name": name, "protocol": "cross-run", "database": db.name,
                         "query": q.name, "runs": [r.folder for r in test],
                         "positive_m": cr.positive_m, "submaps": sum(map(len, runs)),
                         "queries_with_positives": evaluated})
            train = [sm for r in plan.train_runs if r.poses for sm in
                     build.read_run_folder(out, r.folder, r.submap_dir, r.csv_name, r.suffix,
                                           r.clock_hz)]
            tuples = build.build_training_tuples(train, cr.train_positive_m,
                                                 cr.train_non_negative_m)
            path = out / f"training_queries_{name}.pickle"
            write_training_pickle(path, tuples)
            sets.append({"name": name, "protocol": "training", "file": path.name,
                         "positive_m": cr.train_positive_m,
                         "non_negative_m": cr.train_non_negative_m, "tuples": len(tuples),
                         "disjoint_from": f"{name} (outside its test regions by "
                                          f"{cr.buffer_m} m)"})
        if ins is not None:
            for r in plan.test_sequences:
                scans = build.read_run_folder(out, r.folder, r.submap_dir, r.csv_name, r.suffix,
                                              r.clock_hz)
                s = build.build_insession_set(r.folder, out, scans)
                path = build.write_insession_set(s, out, ins.exclude_s, ins.revisit_m)
                tt, revisit = build.insession_cutoffs(s.timestamps, s.positions, ins.exclude_s,
                                                      ins.revisit_m)
                sets.append({"name": r.folder, "protocol": "in-session", "database": path.name,
                             "exclude_s": ins.exclude_s, "revisit_m": ins.revisit_m,
                             "scans": len(scans), "queries": int((tt > 0).sum()),
                             "revisits": int(revisit.sum()),
                             "reverse_revisits": reverse_revisits(r, tt, revisit, ins.revisit_m),
                             "no_match_queries": int(((tt > 0) & ~revisit).sum())})
            if plan.train_sequences:
                train = [sm for r in plan.train_sequences for sm in
                         build.read_run_folder(out, r.folder, r.submap_dir, r.csv_name,
                                               r.suffix, r.clock_hz)]
                tuples = build.build_training_tuples(train, ins.train_positive_m,
                                                     ins.train_non_negative_m)
                path = out / f"training_queries_{name}_insession.pickle"
                write_training_pickle(path, tuples)
                sets.append({"name": f"{name}_insession", "protocol": "training",
                             "file": path.name, "positive_m": ins.train_positive_m,
                             "non_negative_m": ins.train_non_negative_m, "tuples": len(tuples),
                             "disjoint_from": ", ".join(r.folder for r in plan.test_sequences)
                                              + " (separate drives)"})
        envs.append({
            "name": name, "style": plan.spec.style, "size_m": list(plan.spec.size_m),
            "seed_spawn_key": [_key(name)], "utm_origin": list(plan.world.utm_origin),
            "test_regions_easting_northing": [
                [plan.world.utm_origin[1] + x0, plan.world.utm_origin[0] + y0,
                 plan.world.utm_origin[1] + x1, plan.world.utm_origin[0] + y1]
                for x0, y0, x1, y1 in plan.test_regions],
            "runs": [{"folder": r.folder, "submaps": r.submap_dir, "count": len(r.poses),
                      **r.conditions} for r in plan.runs()],
        })
    summary = {
        "generator": "ualpr generate",
        "formats": {"cross_run": "PointNetVLAD .bin float64 4096x3 in [-1, 1]",
                    "insession": "MulRan-style .npy float64 4096x4 (x, y, z centred, km; "
                                 "reflectance)"},
        "seed": config.seed,
        "environments": envs,
        "sets": sets,
        "config": config.model_dump(mode="json"),
    }
    write_text_atomic(out / "benchmark.json", json.dumps(summary, indent=1, sort_keys=False)
                      + "\n")
    return summary


def reverse_revisits(run: RunPlan, tt: np.ndarray, revisit: np.ndarray,
                     revisit_m: float) -> int:
    """How many revisit queries of an in-session run are driven in the reverse direction: the
    nearest scan of the query's database heads more than 90 degrees away."""
    from scipy.spatial import cKDTree

    xy = np.array([[p.x, p.y] for p in run.poses]).reshape(-1, 2)
    yaw = np.array([p.yaw for p in run.poses])
    count = 0
    for i in np.flatnonzero(revisit):
        _, j = cKDTree(xy[: tt[i]]).query(xy[i], distance_upper_bound=revisit_m)
        if j < tt[i] and abs(np.angle(np.exp(1j * (yaw[i] - yaw[j])))) > np.pi / 2:
            count += 1
    return count


def default_workers() -> int:
    return max(1, min(2, os.cpu_count() or 1))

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
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np

from ualpr.data import build
from ualpr.data.formats import (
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
from ualpr.data.safe_pickle import TrainingTuple
from ualpr.data.sets import REVERSE_DEG, heading_changes
from ualpr.data.synthetic.config import WorldsConfig
from ualpr.data.synthetic.lidar import Lidar, LidarConfig, Pose, Scene, Weather
from ualpr.data.synthetic.plan import (
    EnvPlan,
    RunPlan,
    env_key,
    plan_environment,
    seed_for,
)
from ualpr.fileio import remove_stale_temps, write_text_atomic
from ualpr.parallel import map_in_workers

WEATHER = {
    "clear": Weather(),
    "rain": Weather(range_noise_scale=3.0, dropout_scale=2.5),
    "fog": Weather(range_noise_scale=1.5, dropout_scale=4.0, max_range_m=45.0),
}


# --------------------------------------------------------------------------- submaps
def lidar_config(config: WorldsConfig, environment: str | None = None) -> LidarConfig:
    """The lidar of `environment` (its own sensor, else the config's)."""
    return (config.sensor if environment is None else config.sensor_of(environment)).lidar_config()


def submap_config(config: WorldsConfig, environment: str | None = None) -> SubmapConfig:
    s = config.submap
    sensor = config.sensor if environment is None else config.sensor_of(environment)
    return SubmapConfig(s.min_range_m, s.max_range_m, s.crop_m, s.ground, s.ground_threshold_m,
                        sensor.mount_height_m)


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
        self.lidars: dict[str, tuple[Lidar, SubmapConfig]] = {}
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
        if env not in self.lidars:
            self.lidars[env] = (Lidar(lidar_config(self.config, env)),
                                submap_config(self.config, env))
        lidar, cfg = self.lidars[env]
        run = next(r for r in plan.runs() if r.folder == folder and r.submap_dir == submap_dir)
        scene = self.scene(plan, run)
        weather = WEATHER[run.conditions["weather"]]
        for i in indices:
            rng = np.random.default_rng(seed_for(self.config.seed, *run.seed_keys, i))
            arr = render_submap(lidar, scene, run.poses[i], weather, rng, cfg,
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
            for n in map_in_workers(_run_task, tasks, workers, initializer=_init_worker,
                                    initargs=(config, out), start_method=method):
                bar.update(n)
    summary = write_sets(config, plans, out)
    if preview:
        from ualpr.data.synthetic.preview import write_previews

        summary["previews"] = write_previews(plans, out)
    return summary


def write_sets(config: WorldsConfig, plans: list[EnvPlan], out: Path) -> dict:
    """CSVs, then pickles (via `ualpr.data.build`), then benchmark.json: the last writes."""
    sets: list[dict] = []
    envs: list[dict] = []
    training: dict[str, dict[int, TrainingTuple]] = {}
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
                         "positive_m": cr.positive_m, "place_radius_m": cr.positive_m,
                         "submaps": sum(map(len, runs)),
                         "queries_with_positives": evaluated})
            train = [sm for r in plan.train_runs if r.poses for sm in
                     build.read_run_folder(out, r.folder, r.submap_dir, r.csv_name, r.suffix,
                                           r.clock_hz)]
            tuples = build.build_training_tuples(train, cr.train_positive_m,
                                                 cr.train_non_negative_m)
            training[name] = tuples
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
                scans = [replace(sm, yaw=p.yaw) for sm, p in zip(scans, r.poses, strict=True)]
                s = build.build_insession_set(r.folder, out, scans)
                path = build.write_insession_set(s, out, ins.exclude_s, ins.revisit_m)
                tt, revisit = build.insession_cutoffs(s.timestamps, s.positions, ins.exclude_s,
                                                      ins.revisit_m)
                sets.append({"name": r.folder, "protocol": "in-session", "database": path.name,
                             "exclude_s": ins.exclude_s, "revisit_m": ins.revisit_m,
                             "place_radius_m": ins.revisit_m, "scans": len(scans),
                             "queries": int((tt > 0).sum()),
                             "revisits": int(revisit.sum()),
                             "reverse_revisits": int((heading_changes(
                                 s.positions, s.yaws, tt, ins.revisit_m) > REVERSE_DEG).sum()),
                             "no_match_queries": int(((tt > 0) & ~revisit).sum())})
            if plan.train_sequences:
                train = [sm for r in plan.train_sequences for sm in
                         build.read_run_folder(out, r.folder, r.submap_dir, r.csv_name,
                                               r.suffix, r.clock_hz)]
                tuples = build.build_training_tuples(train, ins.train_positive_m,
                                                     ins.train_non_negative_m)
                training[f"{name}_insession"] = tuples
                path = out / f"training_queries_{name}_insession.pickle"
                write_training_pickle(path, tuples)
                sets.append({"name": f"{name}_insession", "protocol": "training",
                             "file": path.name, "positive_m": ins.train_positive_m,
                             "non_negative_m": ins.train_non_negative_m, "tuples": len(tuples),
                             "disjoint_from": ", ".join(r.folder for r in plan.test_sequences)
                                              + " (separate drives)"})
        envs.append({
            "name": name, "style": plan.spec.style, "size_m": list(plan.spec.size_m),
            "sensor": config.sensor_of(name).model_dump(mode="json"),
            "seed_spawn_key": [env_key(name)], "utm_origin": list(plan.world.utm_origin),
            "test_regions_easting_northing": [
                [plan.world.utm_origin[1] + x0, plan.world.utm_origin[0] + y0,
                 plan.world.utm_origin[1] + x1, plan.world.utm_origin[0] + y1]
                for x0, y0, x1, y1 in plan.test_regions],
            "runs": [{"folder": r.folder, "submaps": r.submap_dir, "count": len(r.poses),
                      **r.conditions} for r in plan.runs()],
        })
    for mix, parts in config.training_mixes.items():
        tuples = build.pool_training_tuples([training[p] for p in parts])
        path = out / f"training_queries_{mix}.pickle"
        write_training_pickle(path, tuples)
        sets.append({"name": mix, "protocol": "training", "file": path.name, "mix_of": parts,
                     "tuples": len(tuples), "disjoint_from": "the test regions and sequences "
                                                            "of its parts"})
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


def default_workers() -> int:
    return max(1, min(2, os.cpu_count() or 1))

"""Raw recordings to a benchmark folder: what `ualpr prepare` does.

A user's own robot recordings (read by `ualpr.data.raw`) become submaps and pickles in exactly the
layouts the world generator and the real benchmarks use, so training and evaluation cannot tell
them apart:

- **in-session** (one recording, MulRan style): `<out>/<name>/Ouster/<ns>.npy` (4096 x 4:
  x, y, z, intensity), `<out>/<name>/scan_positions.csv` and `<name>_evaluation_database.pickle`
  (with the released code's `tt` / `revisit`);
- **cross-run** (several recordings of one area, PointNetVLAD style):
  `<out>/<name>/<run>/pointcloud_20m/<us>.bin` + `pointcloud_locations_20m.csv` per run and
  `<name>_evaluation_database.pickle` / `<name>_evaluation_query.pickle`;
- both: `training_queries_<name>.pickle` (MinkLoc3D tuples) and `prepare_summary.json`.

These are the world generator's layouts (`ualpr.data.synthetic.generate`). Per submap: keyframe
scans are picked every `spacing_m` metres; each scan in the keyframe's distance window
(`accumulate_m`) is cleaned (non-finite points dropped), range-limited (to `crop_m` plus half the
window, so the ground fit stays local as in `make_submap`) and ground-removed in its own sensor
frame, moved into the keyframe's frame by the poses, cropped,
then downsampled to exactly 4096 points and normalised, all with `ualpr.data.preprocess`.
Randomness is seeded per scan and per keyframe, so the output does not depend on `workers`.
Submap files are written atomically and skipped when present (resume); pickles are written last.
"""

from __future__ import annotations

import json
import math
import os
import re
import time
from collections import Counter, OrderedDict
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Literal

import numpy as np

from ualpr.data import preprocess as pp
from ualpr.data.build import (
    build_cross_run_set,
    build_insession_set,
    build_training_tuples,
    insession_cutoffs,
    write_cross_run_set,
    write_insession_set,
)
from ualpr.data.formats import (
    Locations,
    write_locations_csv,
    write_mulran_npy,
    write_pointnetvlad_bin,
    write_training_pickle,
)
from ualpr.data.raw import (
    Recording,
    discover_recordings,
    load_scan,
    planar_positions,
    read_recording,
    read_transform,
)
from ualpr.data.sets import Submap
from ualpr.errors import ConfigError, DataFormatError, UalprError
from ualpr.fileio import check_output_dir, remove_stale_temps, write_text_atomic
from ualpr.parallel import map_in_workers

Protocol = Literal["in-session", "cross-run"]
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


@dataclass(frozen=True)
class PrepareOptions:
    """Everything that decides the output (the worker count does not, so it is not here).

    `spacing_m`, `train_negative_m` and `scale` default by protocol: in-session every scan, 20 m,
    MulRan scale; cross-run every 10 m, 50 m, PointNetVLAD scale (the `.bin` layout requires it).
    """

    protocol: Protocol = "in-session"
    name: str = "prepared"
    exclude_s: float = 90.0
    revisit_m: float = 10.0
    positive_m: float = 25.0
    train_positive_m: float = 10.0
    train_negative_m: float | None = None
    spacing_m: float | None = None
    accumulate_m: float = 0.0
    min_range_m: float = 0.1
    max_range_m: float = 80.0
    crop_m: float = 25.0
    ground: Literal["ransac", "height", "none"] = "ransac"
    ground_threshold_m: float = 0.2
    sensor_height_m: float | None = None
    min_points: int = 1024
    scale: Literal["pointnetvlad", "mulran"] | None = None
    pose_tolerance_s: float = 0.05
    on_bad_scan: Literal["error", "skip"] = "error"
    seed: int = 0

    def submap_config(self) -> pp.SubmapConfig:
        """The per-scan submap recipe of these options (`ualpr.data.recipe`): a single scan
        made the way `prepare` makes each of its submaps."""
        return pp.SubmapConfig(self.min_range_m, self.max_range_m, self.crop_m, self.ground,
                               self.ground_threshold_m, self.sensor_height_m, pp.POINTS,
                               min_points=0)

    def resolved(self) -> PrepareOptions:
        """A copy with the protocol defaults filled in and every value checked."""
        insession = self.protocol == "in-session"
        for f in fields(self):  # nan / inf pass comparisons like `>= 0` or make them all fail
            value = getattr(self, f.name)
            if isinstance(value, float) and not math.isfinite(value):
                option = "exclude-seconds" if f.name == "exclude_s" else f.name.replace("_", "-")
                raise ConfigError(f"--{option} must be a finite number, got {value!r}")
        if not (isinstance(self.seed, int) and 0 <= self.seed < 1 << 63):
            raise ConfigError(f"--seed must be an integer in [0, 2**63), got {self.seed!r}")
        if self.protocol not in ("in-session", "cross-run"):
            raise ConfigError(f"--protocol must be in-session or cross-run, not {self.protocol!r}")
        if not _NAME.match(self.name):
            raise ConfigError(f"--name {self.name!r}: use letters, digits, '_', '-' and '.'")
        scale = self.scale or ("mulran" if insession else "pointnetvlad")
        if not insession and scale != "pointnetvlad":
            raise ConfigError("cross-run submaps are PointNetVLAD .bin files, always on the "
                              "[-1, 1] scale; --scale mulran applies to in-session only")
        out = PrepareOptions(**{
            **asdict(self),
            "spacing_m": self.spacing_m if self.spacing_m is not None else
            (0.0 if insession else 10.0),
            "train_negative_m": self.train_negative_m if self.train_negative_m is not None else
            (20.0 if insession else 50.0),
            "scale": scale,
        })
        checks = [
            (out.spacing_m >= 0, "--spacing-m must be >= 0"),
            (out.accumulate_m >= 0, "--accumulate-m must be >= 0"),
            (0 <= out.min_range_m < out.max_range_m, "need 0 <= --min-range-m < --max-range-m"),
            (out.crop_m > 0, "--crop-m must be > 0"),
            (1 <= out.min_points <= 10_000_000, "--min-points must be in 1..10000000"),
            (out.pose_tolerance_s >= 0, "--pose-tolerance-s must be >= 0"),
            (out.ground_threshold_m > 0, "--ground-threshold-m must be > 0"),
            (out.sensor_height_m is None or out.sensor_height_m > 0,
             "--sensor-height-m must be > 0"),
            (out.ground in ("ransac", "height", "none"), "--ground: ransac, height or none"),
            (out.on_bad_scan in ("error", "skip"), "--on-bad-scan: error or skip"),
            (out.exclude_s >= 0 and out.revisit_m > 0 and out.positive_m > 0,
             "thresholds must be positive"),
            (0 < out.train_positive_m <= out.train_negative_m,  # type: ignore[operator]
             "need 0 < train positive distance <= train negative distance"),
        ]
        for ok, message in checks:
            if not ok:
                raise ConfigError(message)
        return out


@dataclass
class RunSummary:
    """What happened to one recording."""

    run: str
    input: str
    scans_found: int = 0
    scans_with_pose: int = 0
    keyframes: int = 0
    submaps_written: int = 0
    submaps_resumed: int = 0
    scans_loaded: int = 0
    points_dropped_nonfinite: int = 0
    skipped: dict[str, int] = field(default_factory=dict)


@dataclass
class PrepareSummary:
    """The whole preparation, written to `prepare_summary.json` and printed."""

    format: str
    protocol: str
    name: str
    out: str
    options: dict
    runs: list[RunSummary]
    skipped: dict[str, int] = field(default_factory=dict)
    bad_scans: list[str] = field(default_factory=list)  # first messages of skipped bad files
    submaps: int = 0
    queries: int = 0
    revisits: int = 0
    training_tuples: int = 0
    training_tuples_with_positives: int = 0
    outputs: dict[str, str] = field(default_factory=dict)
    # every set prepared into this folder so far, by name: its protocol and place radius (the
    # radius belongs to the set: `ualpr.data.sets.stated_radius` reads it back)
    sets: dict[str, dict] = field(default_factory=dict)
    seconds: float = 0.0
    scans_per_s: float = 0.0
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)

    def lines(self) -> list[str]:
        """A short human summary: scans read, skipped per reason, revisits found."""
        found = sum(r.scans_found for r in self.runs)
        loaded = sum(r.scans_loaded for r in self.runs)
        resumed = sum(r.submaps_resumed for r in self.runs)
        out = [
            f"prepared {self.name!r} ({self.protocol}, {self.format}) in {self.out}",
            f"  runs: {len(self.runs)}; scans found: {found}; scans read: {loaded} "
            f"({self.scans_per_s:.1f} scans/s)",
            f"  submaps: {self.submaps} ({resumed} already on disk)",
        ]
        if self.skipped:
            reasons = ", ".join(f"{k} {v}" for k, v in sorted(self.skipped.items()))
            out.append(f"  skipped: {reasons}")
        else:
            out.append("  skipped: none")
        nonfinite = sum(r.points_dropped_nonfinite for r in self.runs)
        if nonfinite:
            out.append(f"  points dropped as NaN/infinite: {nonfinite}")
        what = ("revisits" if self.protocol == "in-session"
                else "queries with a match in another run")
        out.append(f"  queries: {self.queries}; {what}: {self.revisits}")
        out.append(f"  training tuples: {self.training_tuples} "
                   f"({self.training_tuples_with_positives} with positives)")
        out += [f"  warning: {w}" for w in self.warnings]
        return out


# --------------------------------------------------------------------------- planning
def select_keyframes(positions: np.ndarray, spacing_m: float) -> np.ndarray:
    """Indices of the scans kept as submaps: the first, then each scan at least `spacing_m` away
    (planar) from the previous keyframe; every scan when `spacing_m` is 0."""
    positions = np.asarray(positions, np.float64).reshape(-1, 2)
    if spacing_m <= 0 or len(positions) == 0:
        return np.arange(len(positions))
    keep = [0]
    last = positions[0]
    for i in range(1, len(positions)):
        if np.hypot(*(positions[i] - last)) >= spacing_m:
            keep.append(i)
            last = positions[i]
    return np.asarray(keep, np.int64)


def accumulation_windows(
    positions: np.ndarray, keyframes: np.ndarray, accumulate_m: float
) -> list[np.ndarray]:
    """Per keyframe, the scans whose travelled (planar path) distance lies within
    `accumulate_m / 2` of the keyframe's, keyframe first; just the keyframe when 0."""
    keyframes = np.asarray(keyframes, np.int64)
    if accumulate_m <= 0:
        return [np.array([k]) for k in keyframes]
    positions = np.asarray(positions, np.float64).reshape(-1, 2)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(positions, axis=0).T))])
    lo = np.searchsorted(s, s[keyframes] - accumulate_m / 2, side="left")
    hi = np.searchsorted(s, s[keyframes] + accumulate_m / 2, side="right")
    out = []
    for k, a, b in zip(keyframes, lo, hi):
        window = np.arange(a, b)
        out.append(np.concatenate([[k], window[window != k]]))
    return out


# --------------------------------------------------------------------------- per submap (worker)
@dataclass(frozen=True)
class _Task:
    run: int
    keyframe: int
    out_path: str  # absolute
    scans: tuple[tuple[int, str], ...]  # (scan index, file), keyframe first
    relative_poses: np.ndarray  # (w, 4, 4): scan frame -> keyframe frame


@dataclass
class _Result:
    run: int
    keyframe: int
    status: str  # "written", "resumed" or a skip reason
    loaded: int = 0
    nonfinite: int = 0
    bad: tuple[tuple[str, str], ...] = ()  # (file, message) of unreadable scans


_OPTIONS: PrepareOptions | None = None
_CACHE: OrderedDict = OrderedDict()
_CACHE_SIZE = 64


def _init_worker(options: PrepareOptions) -> None:
    global _OPTIONS
    _OPTIONS = options
    _CACHE.clear()


def clean_scan(
    points: np.ndarray, options: PrepareOptions, rng: np.random.Generator
) -> tuple[np.ndarray, int]:
    """A raw scan in its sensor frame, minus non-finite points, outside the range limits, and
    the ground; also returns how many non-finite points were dropped."""
    finite = np.isfinite(points[:, :3]).all(axis=1)
    pts = points if finite.all() else points[finite]
    reach = min(options.max_range_m, options.crop_m + options.accumulate_m / 2)
    pts = pts[pp.range_mask(pts, options.min_range_m, reach)]
    pts = pts[pp.ground_mask(pts, rng, options.submap_config())]
    return pts, int((~finite).sum())


def _cleaned(
    run: int, index: int, path: str, options: PrepareOptions
) -> tuple[np.ndarray, int, int]:
    """`clean_scan` of one file, seeded by (seed, run, scan index); a few are kept for the
    windows of neighbouring keyframes. Returns the points, whether the file was read now (1/0)
    and the non-finite points dropped now."""
    key = (run, index)
    if key in _CACHE:
        _CACHE.move_to_end(key)
        return _CACHE[key], 0, 0
    raw = load_scan(path)
    rng = np.random.default_rng([options.seed, run, index, 0])
    pts, nonfinite = clean_scan(raw, options, rng)
    _CACHE[key] = pts
    while len(_CACHE) > _CACHE_SIZE:
        _CACHE.popitem(last=False)
    return pts, 1, nonfinite


def _moved(points: np.ndarray, rel: np.ndarray) -> np.ndarray:
    """`points` (x, y, z, features) under the rigid transform `rel`, elementwise (no BLAS
    threads competing with the worker processes)."""
    out = np.empty_like(points)
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    for i in range(3):
        out[:, i] = rel[i, 0] * x + rel[i, 1] * y + rel[i, 2] * z + rel[i, 3]
    out[:, 3:] = points[:, 3:]
    return out


def _process(task: _Task) -> _Result:
    options = _OPTIONS
    assert options is not None, "worker not initialised"
    if os.path.exists(task.out_path):
        return _Result(task.run, task.keyframe, "resumed")
    parts, loaded, nonfinite, bad = [], 0, 0, []
    for (index, path), rel in zip(task.scans, task.relative_poses):
        try:
            pts, read_now, dropped = _cleaned(task.run, index, path, options)
        except DataFormatError as exc:
            if options.on_bad_scan == "error":
                raise
            bad.append((path, str(exc)))
            if index == task.keyframe:
                return _Result(task.run, task.keyframe, "unreadable_scan", loaded, nonfinite,
                               tuple(bad))
            continue
        loaded += read_now
        nonfinite += dropped
        parts.append(pts if index == task.keyframe else _moved(pts, rel))
    if len(parts) == 1:
        pts = parts[0]  # already within crop_m: clean_scan's reach is crop_m without a window
    else:
        pts = np.concatenate(parts)
        pts = pts[np.einsum("ij,ij->i", pts[:, :3], pts[:, :3]) <= options.crop_m ** 2]
    if len(pts) < options.min_points:
        return _Result(task.run, task.keyframe, "too_few_points", loaded, nonfinite, tuple(bad))
    rng = np.random.default_rng([options.seed, task.run, task.keyframe, 1])
    sub = pp.downsample_to(pts, rng, pp.POINTS)
    if options.scale == "pointnetvlad":
        sub = pp.normalise_pointnetvlad(sub[:, :3])
    else:
        sub = pp.normalise_mulran(sub)
    if not np.isfinite(sub).all():  # never write a broken submap
        return _Result(task.run, task.keyframe, "degenerate_submap", loaded, nonfinite, tuple(bad))
    if task.out_path.endswith(".bin"):
        write_pointnetvlad_bin(task.out_path, sub)
    else:
        write_mulran_npy(task.out_path, sub)
    return _Result(task.run, task.keyframe, "written", loaded, nonfinite, tuple(bad))


# --------------------------------------------------------------------------- driver
def _run_names(recordings: list[Recording]) -> list[str]:
    base = [re.sub(r"[^A-Za-z0-9_.-]", "_", r.root.name) or "run" for r in recordings]
    counts = Counter(base)
    return [b if counts[b] == 1 else f"{b}_{i}" for i, b in enumerate(base)]


def _submap_path(options: PrepareOptions, run_name: str, t: float) -> str:
    if options.protocol == "in-session":
        return f"{options.name}/Ouster/{int(round(t * 1e9))}.npy"
    return f"{options.name}/{run_name}/pointcloud_20m/{int(round(t * 1e6))}.bin"


def _check_resume(out: Path, fingerprint: dict) -> None:
    """Refuse to resume into a folder prepared with other inputs or options (it would mix)."""
    path = out / f".prepare_{fingerprint['options']['name']}.json"
    text = json.dumps(fingerprint, indent=1, sort_keys=True)
    if path.exists() and path.read_text() != text:
        raise UalprError(
            f"{out}: already holds {fingerprint['options']['name']!r} prepared from other inputs "
            f"or options ({path}); use another --out or --name, or delete it"
        )
    write_text_atomic(path, text)


def prepare(
    fmt: str,
    inputs: Sequence[str | Path],
    out_dir: str | Path,
    options: PrepareOptions = PrepareOptions(),
    workers: int = 2,
    poses_path: str | Path | None = None,
    progress: bool = True,
    transforms: Sequence[str | Path | None] | None = None,
) -> PrepareSummary:
    """Turn raw recordings into a benchmark folder; returns (and writes) the summary.

    in-session takes exactly one recording; cross-run takes two or more (several `inputs`, or one
    folder of recordings). `transforms`: per input, a 4 x 4 transform file mapping that
    recording's world frame into the common one (None: already in it), for recordings whose
    poses come from separate SLAM runs. Raises `DataFormatError` for bad input files (see
    docs/prepare.md).
    """
    start = time.perf_counter()
    options = options.resolved()
    out = Path(out_dir)
    check_output_dir(out)
    paths = discover_recordings(fmt, list(inputs))
    if options.protocol == "in-session" and len(paths) != 1:
        raise ConfigError(f"in-session takes one recording, found {len(paths)}: "
                          + ", ".join(map(str, paths)))
    if options.protocol == "cross-run" and len(paths) < 2:
        raise ConfigError(f"cross-run needs two or more recordings of the same area, found "
                          f"{len(paths)}")
    if poses_path is not None and len(paths) != 1:
        raise ConfigError("--poses names one pose file, so it takes exactly one recording")
    if transforms is not None and (len(transforms) != len(inputs) or len(paths) != len(inputs)):
        raise ConfigError(f"--transform takes one file (or '-') per --input recording: "
                          f"{len(transforms)} for {len(paths)} recordings")
    recordings = [read_recording(fmt, p, poses_path, options.pose_tolerance_s) for p in paths]
    for rec, transform in zip(recordings, transforms or [None] * len(recordings), strict=True):
        if transform is not None:
            rec.poses = read_transform(transform) @ rec.poses
    names = _run_names(recordings)
    out.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(out)  # what a killed run was writing when it died
    _check_resume(out, {"format": fmt, "inputs": [str(p.resolve()) for p in paths],
                        "poses": str(Path(poses_path).resolve()) if poses_path else None,
                        "options": asdict(options),
                        **({"transforms": [None if t is None else str(Path(t).resolve())
                                           for t in transforms]} if transforms else {})})

    runs: list[RunSummary] = []
    tasks: list[_Task] = []
    for r, (rec, name) in enumerate(zip(recordings, names)):
        xy = rec.positions()
        keyframes = select_keyframes(xy, options.spacing_m)
        windows = accumulation_windows(xy, keyframes, options.accumulate_m)
        runs.append(RunSummary(name, str(rec.root), len(rec) + sum(rec.skipped.values()),
                               len(rec), len(keyframes), skipped=dict(rec.skipped)))
        for k, window in zip(keyframes, windows):
            inv = np.linalg.inv(rec.poses[k])
            tasks.append(_Task(
                run=r, keyframe=int(k),
                out_path=str(out / _submap_path(options, name, rec.timestamps[k])),
                scans=tuple((int(j), str(rec.paths[j])) for j in window),
                relative_poses=inv[None] @ rec.poses[window],
            ))

    results = _run_tasks(tasks, options, workers, progress, f"prepare {options.name}")

    skipped: Counter = Counter()
    bad_seen: dict[str, str] = {}
    written: list[list[int]] = [[] for _ in recordings]
    for res in results:
        run = runs[res.run]
        run.scans_loaded += res.loaded
        run.points_dropped_nonfinite += res.nonfinite
        for path, message in res.bad:
            bad_seen.setdefault(path, message)
        if res.status == "written":
            run.submaps_written += 1
        elif res.status == "resumed":
            run.submaps_resumed += 1
        else:
            run.skipped[res.status] = run.skipped.get(res.status, 0) + 1
            continue
        written[res.run].append(res.keyframe)
    for run in runs:
        skipped.update(run.skipped)
    if bad_seen:
        skipped["unreadable_scan_files"] = len(bad_seen)

    summary = PrepareSummary(
        format=fmt, protocol=options.protocol, name=options.name, out=str(out),
        options=asdict(options), runs=runs, skipped=dict(skipped),
        bad_scans=[m for m in list(bad_seen.values())[:20]],
    )
    submaps = [
        [Submap(_submap_path(options, names[r], rec.timestamps[k]),
                float(planar_positions(rec.poses[k])[0, 0]),
                float(planar_positions(rec.poses[k])[0, 1]), float(rec.timestamps[k]),
                float(np.arctan2(rec.poses[k][1, 0], rec.poses[k][0, 0])))
         for k in written[r]]
        for r, rec in enumerate(recordings)
    ]
    for r, run in enumerate(submaps):
        if not run:
            raise DataFormatError(f"{recordings[r].root}: no submap could be made "
                                  f"(skipped: {runs[r].skipped})")
    summary.submaps = sum(len(s) for s in submaps)
    _write_sets(out, options, names, submaps, summary)
    summary.sets = {**_sets_prepared_before(out / "prepare_summary.json"), options.name: {
        "protocol": options.protocol,
        "place_radius_m": options.revisit_m if options.protocol == "in-session"
        else options.positive_m}}
    summary.seconds = time.perf_counter() - start
    loaded = sum(r.scans_loaded for r in runs)
    summary.scans_per_s = loaded / summary.seconds if summary.seconds > 0 else 0.0
    summary_path = out / "prepare_summary.json"
    summary.outputs["summary"] = str(summary_path)
    write_text_atomic(summary_path, json.dumps(summary.to_dict(), indent=2) + "\n")
    return summary


def _sets_prepared_before(path: Path) -> dict[str, dict]:
    """The `sets` of an earlier preparation into the same folder (several sets may share one),
    so that each keeps its place radius; nothing when there is none or it is unreadable."""
    from ualpr.data.sets import stated_radius

    try:
        before = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return {}
    if not isinstance(before, dict):
        return {}
    sets = before.get("sets")
    if isinstance(sets, dict):
        return {str(k): v for k, v in sets.items() if isinstance(v, dict)}
    name = before.get("name")  # a summary written before `sets` existed: its one set
    try:
        radius = stated_radius(path.parent, name) if isinstance(name, str) else None
    except DataFormatError:
        radius = None
    return {} if radius is None else {name: {"protocol": before.get("protocol"),
                                             "place_radius_m": radius}}


def _run_tasks(tasks: list[_Task], options: PrepareOptions, workers: int, progress: bool,
               desc: str) -> list[_Result]:
    """Process every task, in order; across `workers` processes when more than one."""
    from tqdm import tqdm

    bar = tqdm(total=len(tasks), desc=desc, unit="submap", disable=not progress, leave=False)
    results: list[_Result] = []
    try:
        if workers <= 1 or len(tasks) < 2:
            _init_worker(options)
            for task in tasks:
                results.append(_process(task))
                bar.update()
        else:
            chunk = max(1, min(16, len(tasks) // (4 * workers)))
            for res in map_in_workers(_process, tasks, workers, initializer=_init_worker,
                                      initargs=(options,), chunksize=chunk):
                results.append(res)
                bar.update()
    finally:
        bar.close()
        _CACHE.clear()
    return results


def _write_sets(out: Path, options: PrepareOptions, names: list[str],
                submaps: list[list[Submap]], summary: PrepareSummary) -> None:
    """The pickles (and per-run CSVs), after every submap is on disk."""
    if options.protocol == "in-session":
        run = submaps[0]
        write_locations_csv(
            out / options.name / "scan_positions.csv",
            Locations(np.array([int(Path(s.path).stem) for s in run], np.int64),
                      np.array([s.northing for s in run]), np.array([s.easting for s in run])),
        )
        s = build_insession_set(options.name, out, run)
        path = write_insession_set(s, out, options.exclude_s, options.revisit_m)
        tt, revisit = insession_cutoffs(s.timestamps, s.positions, options.exclude_s,
                                        options.revisit_m)
        summary.queries = int((tt > 0).sum())
        summary.revisits = int(revisit.sum())
        summary.outputs["database"] = str(path)
        if summary.queries == 0:
            summary.warnings.append(f"no queries: the recording is not longer than "
                                    f"--exclude-seconds {options.exclude_s:g}")
        pool = s.scans
    else:
        for name, run in zip(names, submaps):
            write_locations_csv(
                out / options.name / name / "pointcloud_locations_20m.csv",
                Locations(np.array([int(Path(s.path).stem) for s in run], np.int64),
                          np.array([s.northing for s in run]), np.array([s.easting for s in run])),
            )
        c = build_cross_run_set(options.name, out, submaps, positive_m=options.positive_m)
        db_path, q_path = write_cross_run_set(c, out)
        summary.queries = sum(len(q) for q in c.queries)
        summary.revisits = sum(
            any(len(p) for p in entry.values()) for run in c.positives for entry in run
        )
        summary.outputs["database"] = str(db_path)
        summary.outputs["query"] = str(q_path)
        if summary.revisits == 0:
            summary.warnings.append(f"no query has a submap of another run within "
                                    f"{options.positive_m:g} m: do the recordings cover one area "
                                    "in one frame?")
        pool = [s for run in submaps for s in run]
    tuples = build_training_tuples(pool, options.train_positive_m,
                                   options.train_negative_m)  # type: ignore[arg-type]
    train_path = out / f"training_queries_{options.name}.pickle"
    write_training_pickle(train_path, tuples)
    summary.training_tuples = len(tuples)
    summary.training_tuples_with_positives = sum(len(t.positives) > 0 for t in tuples.values())
    summary.outputs["training"] = str(train_path)

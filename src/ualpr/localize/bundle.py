"""A portable map bundle: one folder that `Localizer.load` needs nothing beside.

    MAP/bundle.json      format "ualpr-map", version, ualpr version, method and options, the
                         run folders (relative), the input recipe, threshold + calibration,
                         P(correct | U), place radius, entry count, where the map came from,
                         and the size and sha256 of every other file (`files`)
    MAP/runs/run_0/...   copies of the method's run folders (safetensors weights, config,
                         method.json, recipe.json) and of the runs they name, links relative
    MAP/descriptors.npz  mean (M, N, L) float32 [and variance]
    MAP/entries.npz      names (N,), positions (N, 2) northing/easting, yaw (N,) rad,
                         time_s (N,), poses (N, 4, 4) (NaN where unknown)

No path in it is absolute, so a bundle built on one machine loads after being copied anywhere.
The folder is written beside its destination and renamed into place, so a killed build leaves
no half map. A bundle of another format version is refused on one line, and so is one whose
files are not those it was built with: a flipped byte, a truncated copy, a file of another
bundle or a file added to its runs (a robot's map is checked, not trusted).
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
import os
import shutil
import zipfile
from collections.abc import Mapping
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np
import torch

from ualpr import __version__
from ualpr.data.recipe import InputRecipe
from ualpr.embeddings import Embeddings
from ualpr.errors import UalprError
from ualpr.fileio import read_json

BUNDLE_JSON = "bundle.json"
FORMAT = "ualpr-map"
VERSION = 2  # 2: `files` holds every file's size and sha256; 1 had no hashes
DESCRIPTORS = "descriptors.npz"
ENTRIES = "entries.npz"
LEGACY_JSON = "map.json"  # format 0: an earlier ualpr's map (absolute run paths, no weights)


def save_bundle(loc: Any, directory: str | Path,
                source: Mapping[str, Any] | None = None) -> Path:
    """Write `loc` as a bundle at `directory` (which must not hold a map already)."""
    from ualpr.methods.runs import copy_runs

    directory = Path(directory)
    if (directory / BUNDLE_JSON).exists() or (directory / LEGACY_JSON).exists():
        raise UalprError(f"{directory}: already holds a map; choose another folder or delete it")
    if directory.exists() and (not directory.is_dir() or any(directory.iterdir())):
        raise UalprError(f"{directory}: exists and is not an empty folder")
    runs = loc.record.get("runs") or []
    if not runs and loc.method.needs_runs:
        raise UalprError("this localiser records no run folders (built from a method object); "
                         "build it with Localizer.from_runs to save a bundle")
    if len(loc) == 0:
        raise UalprError("the map is empty: add entries before saving it")
    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = directory.parent / f".tmp-{directory.name}-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        copies = copy_runs([Path(r) for r in runs], tmp / "runs")
        db = loc.database
        arrays = {"mean": db.mean.cpu().numpy()}
        if db.variance is not None:
            arrays["variance"] = db.variance.cpu().numpy()
        with open(tmp / DESCRIPTORS, "wb") as f:
            np.savez(f, **arrays)
        with open(tmp / ENTRIES, "wb") as f:
            np.savez(f, names=np.array(loc.names, dtype=str), positions=loc.positions,
                     yaw=loc.yaws, time_s=loc.times_s, poses=loc.poses)
        record = {
            "format": FORMAT, "version": VERSION, "ualpr_version": __version__,
            "files": _inventory(tmp),
            "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "method": loc.method.name, "options": loc.record.get("options", {}),
            "runs": [c.relative_to(tmp).as_posix() for c in copies],
            "recipe": None if loc.recipe is None else loc.recipe.to_dict(),
            "place_radius_m": loc.place_radius_m, "entries": len(loc),
            "members": int(db.num_members), "dim": int(db.mean.shape[2]),
            "threshold": loc.threshold, "score": loc.score,
            "calibration": _portable(loc.calibration),
            "p_correct": None if loc.p_correct is None else loc.p_correct.to_dict(),
            "source": dict(source or {}),
        }
        (tmp / BUNDLE_JSON).write_text(json.dumps(record, indent=1) + "\n")
        if directory.exists():
            directory.rmdir()  # empty, checked above
        os.replace(tmp, directory)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return directory


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _inventory(directory: Path) -> dict[str, dict[str, Any]]:
    """{relative POSIX path: {bytes, sha256}} of every file in a bundle folder but bundle.json."""
    return {p.relative_to(directory).as_posix(): {"bytes": p.stat().st_size, "sha256": _sha256(p)}
            for p in sorted(directory.rglob("*")) if p.is_file() and p.name != BUNDLE_JSON}


def verify_files(directory: str | Path, record: Mapping[str, Any]) -> None:
    """Every file the bundle lists is there with its recorded size and sha256, and nothing was
    added to its runs; else one line naming the first file that is not what was built."""
    directory = Path(directory)
    where = directory / BUNDLE_JSON
    files = record.get("files")
    if not isinstance(files, dict) or not {DESCRIPTORS, ENTRIES} <= set(files):
        raise UalprError(f"{where}: 'files' must list every file of the bundle with its size "
                         "and sha256")
    for rel, entry in files.items():
        path = _inside(directory, rel, "a file")
        if not (isinstance(entry, dict) and isinstance(entry.get("sha256"), str)
                and type(entry.get("bytes")) is int):
            raise UalprError(f"{where}: files: {rel!r} needs its 'bytes' and 'sha256'")
        if not path.is_file():
            raise UalprError(f"{path}: missing from the map bundle (copy the whole folder)")
        size = path.stat().st_size
        if size != entry["bytes"]:
            raise UalprError(f"{path}: {size} bytes, the bundle recorded {entry['bytes']} "
                             "(truncated or replaced); copy the bundle again or rebuild it")
        if _sha256(path) != entry["sha256"]:
            raise UalprError(f"{path}: its content is not the bundle's (sha256 differs: a "
                             "changed byte, or a file of another bundle); copy the bundle again "
                             "or rebuild it")
    runs = directory / "runs"
    extra = sorted(p.relative_to(directory).as_posix() for p in runs.rglob("*")
                   if p.is_file()) if runs.is_dir() else []
    added = [rel for rel in extra if rel not in files]
    if added:
        raise UalprError(f"{directory / added[0]}: not a file of the map bundle (added after "
                         "it was built); remove it or rebuild the bundle")


def _portable(calibration: Mapping[str, Any] | None) -> dict[str, Any] | None:
    """The calibration record without the absolute paths of its tables (their names stay)."""
    if calibration is None:
        return None
    record = dict(calibration)
    if isinstance(record.get("tables"), list):
        record["tables"] = [Path(str(t)).name for t in record["tables"]]
    return record


def read_bundle_record(directory: str | Path) -> dict[str, Any]:
    """`bundle.json`, checked for its format and version (one-line refusals)."""
    directory = Path(directory)
    path = directory / BUNDLE_JSON
    if not path.is_file():
        if (directory / LEGACY_JSON).is_file():
            raise UalprError(f"{directory}: a map of an earlier ualpr (map.json, format 0: "
                             "absolute run paths, no weights); rebuild it with `ualpr map build`")
        raise UalprError(f"{directory}: not a map bundle (no {BUNDLE_JSON})")
    record = read_json(path, "the map bundle")
    if record.get("format") != FORMAT:
        raise UalprError(f"{path}: not a ualpr map bundle (format is not {FORMAT!r})")
    version = record.get("version")
    if type(version) is not int or version != VERSION:  # not True, not 2.0
        known = type(version) is int
        why = (" was written by a newer ualpr" if known and version > VERSION else
               " holds no content hashes to check its files by; rebuild it with `ualpr map "
               "build`" if known and 1 <= version < VERSION else " is not known")
        raise UalprError(f"{path}: map bundle format version {version!r}{why}; this ualpr "
                         f"({__version__}) reads version {VERSION}")
    return record


def _inside(directory: Path, rel: Any, what: str) -> Path:
    """A relative path of the bundle that stays inside it (a crafted bundle cannot point out)."""
    if not isinstance(rel, str) or not rel:
        raise UalprError(f"{directory / BUNDLE_JSON}: {what} must be a relative path")
    p = PurePosixPath(rel)
    if p.is_absolute() or ".." in p.parts or "\\" in rel:
        raise UalprError(f"{directory / BUNDLE_JSON}: {what} {rel!r} points outside the bundle")
    return directory / Path(*p.parts)


def load_bundle(directory: str | Path, localizer: type, device: str = "auto") -> Any:
    """The `localizer` (the `Localizer` class) a bundle holds: the method from its copied
    runs, the stored map."""
    from ualpr.devices import resolve_device
    from ualpr.methods import load_method_config

    directory = Path(directory)
    record = read_bundle_record(directory)
    verify_files(directory, record)
    where = directory / BUNDLE_JSON
    runs = record.get("runs")
    config = load_method_config(str(record.get("method")))
    if not isinstance(runs, list) or (not runs and config.cls.needs_runs):
        raise UalprError(f"{where}: 'runs' must list the bundle's run folders")
    paths = [_inside(directory, r, "a run folder") for r in runs]
    options = record.get("options") or {}
    if not isinstance(options, dict):
        raise UalprError(f"{where}: 'options' must be an object")
    method = config.cls.from_runs(paths, {**config.options, **options},
                                  device=resolve_device(device))
    recipe = (None if record.get("recipe") is None
              else InputRecipe.from_dict(record["recipe"], f"{where}: recipe"))
    radius = record.get("place_radius_m", 25.0)
    if not (isinstance(radius, (int, float)) and math.isfinite(radius) and radius > 0):
        raise UalprError(f"{where}: place_radius_m must be a positive number")
    loc = localizer(method, recipe, place_radius_m=float(radius),
                    record={"method": config.name, "options": options,
                            "runs": [str(p) for p in paths], "bundle": str(directory)})
    emb, entries = _read_arrays(directory, record)
    loc.add_embeddings(emb, entries["positions"], entries["names"].tolist(),
                       times_s=entries["time_s"], yaws=entries["yaw"], poses=entries["poses"])
    loc.threshold = record.get("threshold")
    if loc.threshold is not None and not (isinstance(loc.threshold, (int, float))
                                          and math.isfinite(loc.threshold)):
        raise UalprError(f"{where}: threshold must be a finite number or null")
    loc.score = record.get("score", "native")
    if loc.score not in ("native", "similarity"):
        raise UalprError(f"{where}: score must be 'native' or 'similarity'")
    loc.calibration = record.get("calibration")
    if record.get("p_correct") is not None:
        from ualpr.calibration import CorrectnessCurve

        try:
            loc.p_correct = CorrectnessCurve.from_dict(record["p_correct"])
        except UalprError as exc:
            raise UalprError(f"{where}: p_correct: {exc}") from None
    return loc


def _read_arrays(directory: Path, record: Mapping[str, Any],
                 ) -> tuple[Embeddings, dict[str, np.ndarray]]:
    def npz(name: str, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
        path = directory / name
        try:
            with np.load(path, allow_pickle=False) as z:
                missing = [k for k in keys if k not in z]
                if missing:
                    raise UalprError(f"{path}: missing array(s) {', '.join(missing)}")
                return {k: z[k] for k in z.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
            raise UalprError(f"{path}: cannot read: {exc}") from None

    d = npz(DESCRIPTORS, ("mean",))
    e = npz(ENTRIES, ("names", "positions", "yaw", "time_s", "poses"))
    mean = d["mean"]
    stated = {key: record.get(key) for key in ("members", "entries", "dim")}
    for key, value in stated.items():
        if type(value) is not int or value < 1:
            raise UalprError(f"{directory / BUNDLE_JSON}: {key} must be a positive integer, "
                             f"got {value!r}")
    m, n, length = stated["members"], stated["entries"], stated["dim"]
    if mean.ndim != 3 or mean.dtype.kind != "f" or mean.shape != (m, n, length):
        raise UalprError(f"{directory / DESCRIPTORS}: mean must be ({m}, {n}, {length}) floats "
                         f"(members, entries, dim of {BUNDLE_JSON}), got {mean.shape} "
                         f"{mean.dtype}")
    var = d.get("variance")
    if var is not None and (var.shape != mean.shape or var.dtype.kind != "f"):
        raise UalprError(f"{directory / DESCRIPTORS}: variance does not match mean")
    shapes = {"names": (n,), "positions": (n, 2), "yaw": (n,), "time_s": (n,),
              "poses": (n, 4, 4)}
    for key, shape in shapes.items():
        if e[key].shape != shape or (key != "names" and e[key].dtype.kind != "f") or \
                (key == "names" and e[key].dtype.kind != "U"):
            raise UalprError(f"{directory / ENTRIES}: {key} must be {shape}, got "
                             f"{e[key].shape} {e[key].dtype}")
    if not np.isfinite(mean).all() or not np.isfinite(e["positions"]).all():
        raise UalprError(f"{directory}: NaN or infinite descriptors or positions")
    emb = Embeddings(torch.from_numpy(mean.astype(np.float32)),
                     None if var is None else torch.from_numpy(var.astype(np.float32)))
    return emb, e

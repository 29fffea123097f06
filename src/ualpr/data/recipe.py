"""The input recipe of a trained network: how a raw scan in metres becomes the cloud it expects.

A network only works on clouds made the way its training submaps were: the same range limits,
crop, ground removal, number of points and normalisation, in the same frame. The trainer writes
the recipe of its training data into every run (`recipe.json`, see `recipe_of_training_data`),
method runs inherit their teacher's (`ualpr.methods.runs.run_recipe`), and `ualpr.localize`
applies it to raw scans with `InputRecipe.apply`, which is `ualpr.data.preprocess.make_submap`,
the code the world generator and `ualpr prepare` make submaps with.

Frames: `sensor` submaps are in the scanner's own frame (MulRan, `ualpr prepare`, the generated
in-session sequences); `map-aligned` submaps are rotated by the scan's heading so that x points
east and y north (Oxford / NUS, the generated cross-run runs), so applying the recipe needs the
scan's yaw. Runs trained on external pickles get a recipe with `known = False`: the submaps'
making is not recorded, so raw scans are refused rather than guessed at.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from ualpr.data import preprocess as pp
from ualpr.errors import DataFormatError, UalprError

RECIPE_JSON = "recipe.json"
Frame = Literal["sensor", "map-aligned"]
# A raw scan in metres spans metres to tens of metres; one whose every point lies within this
# distance is a submap that was already normalised (PointNetVLAD's [-1, 1], MulRan's km).
NORMALISED_EXTENT_M = 2.0
MIN_POINTS_IN_CROP = 100


@dataclass(frozen=True)
class InputRecipe:
    """How the training submaps were made (`submap`, `frame`), where that was read (`source`),
    and whether it is known at all (`known`; `notes` say what is uncertain)."""

    submap: pp.SubmapConfig = field(default_factory=pp.SubmapConfig)
    frame: Frame = "sensor"
    # what the networks see: "pointnetvlad" (`ualpr.data.clouds`), or "sensor-origin"
    # (`preprocess.normalise_sensor_origin`: a handcrafted descriptor on raw scans)
    normalisation: Literal["pointnetvlad", "sensor-origin"] = "pointnetvlad"
    known: bool = True
    source: str = ""
    notes: tuple[str, ...] = ()

    # ------------------------------------------------------------------ applying it
    def check_scan(self, scan: np.ndarray, where: str = "scan") -> np.ndarray:
        """The finite (N, 3 + features) float points of a raw scan, or a one-line refusal of
        a cloud that is not a raw scan in metres this recipe can be applied to."""
        if not self.known:
            raise UalprError(f"{where}: the network's input recipe is unknown ({self.source}); "
                             "raw scans cannot be preprocessed as its training submaps were")
        points = np.asarray(scan)
        if points.ndim != 2 or points.shape[1] < 3 or not np.issubdtype(points.dtype,
                                                                         np.number):
            raise UalprError(f"{where}: a raw scan is (N, 3) or (N, 4) numbers, got shape "
                             f"{points.shape} of {points.dtype}")
        if not np.issubdtype(points.dtype, np.floating):
            points = points.astype(np.float64)
        xyz = points[:, :3]
        if not np.isfinite(xyz).all():  # the usual case costs one pass, not a row mask
            points = points[np.isfinite(xyz).all(axis=1)]
            xyz = points[:, :3]
        if len(points) == 0:
            raise UalprError(f"{where}: the scan holds no finite points")
        r2 = np.einsum("ij,ij->i", xyz, xyz)
        extent = float(np.sqrt(r2.max()))
        if extent <= NORMALISED_EXTENT_M:
            raise UalprError(f"{where}: every point is within {NORMALISED_EXTENT_M:g} m of the "
                             f"sensor (farthest {extent:.3g}): this looks like an already "
                             "normalised submap, not a raw scan in metres (use localize_clouds "
                             "for those)")
        reach = min(self.submap.crop_m, self.submap.max_range_m)
        inside = int(np.count_nonzero((r2 > self.submap.min_range_m ** 2) & (r2 <= reach ** 2)))
        if inside < MIN_POINTS_IN_CROP:
            raise UalprError(f"{where}: only {inside} of {len(points)} points lie within "
                             f"{reach:g} m of the sensor (median range "
                             f"{np.sqrt(np.median(r2)):.3g}); expected a scan in metres in the "
                             "sensor frame")
        return points

    def apply(self, scan: np.ndarray, rng: np.random.Generator, yaw: float | None = None,
              where: str = "scan") -> np.ndarray:
        """The network's (P, 3) float32 cloud of one raw scan (N, 3 or 4) in metres, sensor
        frame; `yaw` (rad, the heading of the scan's pose) is needed for map-aligned recipes."""
        points = self.check_scan(scan, where)
        if self.frame == "map-aligned" and yaw is None:
            raise UalprError(f"{where}: this network was trained on map-aligned submaps "
                             "(x east, y north); give each scan's heading (a recording with "
                             "poses) or use a network trained in the sensor frame")
        sub = pp.make_submap(points, rng, self.submap)
        xyz = sub[:, :3]
        if self.frame == "map-aligned":
            c, s = np.cos(yaw), np.sin(yaw)
            xyz = xyz @ np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
        if self.normalisation == "sensor-origin":
            reach = min(self.submap.crop_m, self.submap.max_range_m)
            return pp.normalise_sensor_origin(xyz, reach, self.submap.sensor_height_m or 0.0
                                              ).astype(np.float32)
        return pp.normalise_pointnetvlad(xyz).astype(np.float32)

    # ------------------------------------------------------------------ on disk
    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "notes": list(self.notes)}

    @classmethod
    def from_dict(cls, values: Any, where: str = "recipe") -> InputRecipe:
        if not isinstance(values, dict):
            raise DataFormatError(f"{where}: a recipe is a JSON object")
        try:
            submap = pp.SubmapConfig(**values.get("submap", {}))
            recipe = cls(submap, values.get("frame", "sensor"),
                         values.get("normalisation", "pointnetvlad"),
                         bool(values.get("known", True)), str(values.get("source", "")),
                         tuple(str(n) for n in values.get("notes", ())))
        except (TypeError, ValueError) as exc:
            raise DataFormatError(f"{where}: not a valid input recipe: {exc}") from None
        _check(recipe, where)
        return recipe

    def write(self, folder: str | Path) -> Path:
        from ualpr.fileio import write_text_atomic

        path = Path(folder) / RECIPE_JSON
        write_text_atomic(path, json.dumps(self.to_dict(), indent=2) + "\n")
        return path


def _check(recipe: InputRecipe, where: str) -> None:
    s = recipe.submap
    numbers = (s.min_range_m, s.max_range_m, s.crop_m, s.ground_threshold_m)
    ok = (all(isinstance(v, (int, float)) and np.isfinite(v) for v in numbers)
          and 0 <= s.min_range_m < s.max_range_m and s.crop_m > 0 and s.ground_threshold_m > 0
          and isinstance(s.points, int) and 1 <= s.points <= 1_000_000
          and s.ground in ("ransac", "height", "none")
          and recipe.frame in ("sensor", "map-aligned")
          and recipe.normalisation in ("pointnetvlad", "sensor-origin"))
    if not ok:
        raise DataFormatError(f"{where}: not a valid input recipe: {recipe.to_dict()}")


def unknown_recipe(why: str) -> InputRecipe:
    return InputRecipe(known=False, source=why, notes=(why,))


def read_recipe(folder: str | Path) -> InputRecipe | None:
    """The `recipe.json` in `folder`, or None when there is none."""
    from ualpr.fileio import read_json

    path = Path(folder) / RECIPE_JSON
    if not path.is_file():
        return None
    return InputRecipe.from_dict(read_json(path, "input recipe"), str(path))


# --------------------------------------------------------------------------- from training data
def recipe_of_training_data(pickle_path: str | Path) -> InputRecipe:
    """What the submaps of a training pickle were made with, from the metadata its folder holds:
    `benchmark.json` (`ualpr generate`), `prepare_summary.json` (`ualpr prepare`), or nothing
    (an external dataset: unknown)."""
    from ualpr.fileio import read_json

    pickle_path = Path(pickle_path)
    folder = pickle_path.parent
    try:
        if (folder / "benchmark.json").is_file():
            return _from_benchmark(read_json(folder / "benchmark.json", "benchmark summary"),
                                   pickle_path.name, folder / "benchmark.json")
        if (folder / "prepare_summary.json").is_file():
            return _from_prepare(read_json(folder / "prepare_summary.json", "prepare summary"),
                                 folder / "prepare_summary.json")
    except (KeyError, TypeError, ValueError, DataFormatError) as exc:
        return unknown_recipe(f"{folder}: its metadata does not say how the submaps were "
                              f"made ({exc})")
    return unknown_recipe(f"{pickle_path.name}: no benchmark.json or prepare_summary.json "
                          "beside it (submaps made outside ualpr)")


def _from_benchmark(summary: dict, pickle_name: str, path: Path) -> InputRecipe:
    config = summary["config"]
    sub = config.get("submap", {})
    sensor = config.get("sensor", {})
    submap = pp.SubmapConfig(
        float(sub.get("min_range_m", 0.1)), float(sub.get("max_range_m", 80.0)),
        float(sub.get("crop_m", 25.0)), sub.get("ground", "ransac"),
        float(sub.get("ground_threshold_m", 0.2)), float(sensor.get("mount_height_m", 1.9)))
    entry = next((s for s in summary.get("sets", []) if s.get("protocol") == "training"
                  and s.get("file") == pickle_name), None)
    if entry is None:
        raise ValueError(f"no training set {pickle_name!r} listed")
    parts = entry.get("mix_of") or [entry["name"]]
    frames = {"sensor" if str(p).endswith("_insession") else "map-aligned" for p in parts}
    notes: tuple[str, ...] = ()
    if len(frames) > 1:  # a mix of both: raw scans come in the sensor frame
        notes = ("trained on sensor-frame and map-aligned submaps alike",)
    return InputRecipe(submap, "map-aligned" if frames == {"map-aligned"} else "sensor",
                       source=f"{path.name} ({entry['name']}, ualpr generate)", notes=notes)


def _from_prepare(summary: dict, path: Path) -> InputRecipe:
    from ualpr.data.prepare import PrepareOptions

    options = PrepareOptions(**summary["options"])
    notes: tuple[str, ...] = ()
    if options.accumulate_m > 0:
        notes = (f"training submaps accumulated the scans of {options.accumulate_m:g} m of "
                 "travel; a single scan is sparser",)
    return InputRecipe(options.submap_config(), "sensor",
                       source=f"{path.name} (ualpr prepare)", notes=notes)


def with_frame(recipe: InputRecipe, frame: Frame) -> InputRecipe:
    return replace(recipe, frame=frame)

"""A deployable localiser: a map of submaps embedded once, one call per scan, calibrated rejection.

    loc = Localizer.from_runs("standard+spread", ["runs/std"], root, paths, positions)
    loc.set_threshold("cal/threshold.json")     # from `ualpr calibrate`
    hit = loc.localize(cloud)                   # (P, 3) float32, the PointNetVLAD scale
    if hit.accepted: add_loop_closure(hit.northing, hit.easting)

The map is the database of a method (any registered one: Standard, an ensemble, a training-free
score): its submaps' descriptors, embedded once and kept with their positions (`save` / `load`
keep them on disk, so a robot never re-embeds its map). A prediction is accepted when its
uncertainty is at most the calibrated threshold (`ualpr.calibration`); without one nothing is
accepted, since an uncalibrated score says nothing about how often a match is wrong.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from ualpr.calibration import Calibration
from ualpr.embeddings import Embeddings
from ualpr.errors import UalprError
from ualpr.fileio import atomic_path, write_text_atomic
from ualpr.methods.base import Method

MAP_JSON = "map.json"
DESCRIPTORS = "descriptors.npz"
Score = Literal["native", "similarity"]


@dataclass(frozen=True)
class Localization:
    """The best map entry for one scan, its uncertainty, and whether to trust it."""

    index: int  # into the map's paths
    path: str
    northing: float
    easting: float
    uncertainty: float  # the score the threshold applies to (native or similarity)
    similarity: float  # (mean) cosine similarity of the match
    accepted: bool  # uncertainty <= threshold
    threshold: float | None  # None: not calibrated (or infeasible): nothing is accepted


class Localizer:
    """Localise scans against a map with `method`; accept matches by a calibrated threshold."""

    def __init__(
        self, method: Method, database: Embeddings, paths: Sequence[str],
        positions: np.ndarray | torch.Tensor, *, place_radius_m: float = 25.0,
        record: Mapping[str, Any] | None = None,
    ) -> None:
        if len(paths) != len(database):
            raise UalprError(f"{len(paths)} map paths but {len(database)} descriptors")
        if len(paths) == 0:
            raise UalprError("the map is empty")
        self.method = method
        self.paths = list(paths)
        self.database = database.with_positions(np.asarray(positions, np.float64),
                                                place_radius_m)
        self.place_radius_m = float(place_radius_m)
        self.record = dict(record or {"method": method.name})
        self.threshold: float | None = None
        self.score: Score = "native"
        self.calibration: dict[str, Any] | None = None

    # ------------------------------------------------------------------ building a map
    @classmethod
    def from_method(
        cls, method: Method, database_root: str | Path, database_paths: Sequence[str],
        positions: np.ndarray, *, place_radius_m: float = 25.0,
        cache_dir: str | Path | None = None, record: Mapping[str, Any] | None = None,
    ) -> Localizer:
        """Embed the map's submaps (`database_paths` under `database_root`) with `method`."""
        positions = np.asarray(positions, np.float64)
        if positions.shape != (len(database_paths), 2):
            raise UalprError(f"positions must be ({len(database_paths)}, 2) northing/easting, "
                             f"got {positions.shape}")
        emb = method.embed_paths(database_root, list(database_paths), cache_dir=cache_dir)
        return cls(method, emb, database_paths, positions, place_radius_m=place_radius_m,
                   record=record)

    @classmethod
    def from_runs(
        cls, method: str | Path, runs: Sequence[str | Path], database_root: str | Path,
        database_paths: Sequence[str], positions: np.ndarray, *,
        options: Mapping[str, Any] | None = None, place_radius_m: float = 25.0,
        cache_dir: str | Path | None = None, device: str = "cpu",
    ) -> Localizer:
        """The method `method` (a name or a configs/methods YAML, plus `options`) from its run
        folders, and a map of `database_paths` at `positions` (N, 2)."""
        built, record = _build_method(method, runs, options, device)
        record.update(database_root=str(Path(database_root).resolve()))
        return cls.from_method(built, database_root, database_paths, positions,
                               place_radius_m=place_radius_m, cache_dir=cache_dir,
                               record=record)

    # ------------------------------------------------------------------ the threshold
    def set_threshold(self, threshold: float | Calibration | str | Path | None,
                      score: Score = "native") -> None:
        """Accept U <= threshold: a number, a `Calibration`, or a `threshold.json` of
        `ualpr calibrate` (which also names the score and the method it was calibrated for)."""
        self.calibration = None
        if isinstance(threshold, (str, Path)):
            record = _read_json(Path(threshold), "threshold file")
            recorded = str(record.get("method", ""))
            from ualpr.methods import method_names

            if recorded in method_names() and recorded != self.method.name:
                raise UalprError(f"{threshold}: calibrated for method {recorded!r}, "
                                 f"not {self.method.name!r}")
            self.calibration = record
            score = record.get("score", "native")
            threshold = record.get("threshold")
        elif isinstance(threshold, Calibration):
            self.calibration = threshold.to_dict()
            threshold = threshold.threshold
        if score not in ("native", "similarity"):
            raise UalprError(f"unknown score {score!r}: use 'native' or 'similarity'")
        self.threshold = None if threshold is None else float(threshold)
        self.score = score

    # ------------------------------------------------------------------ localising
    def localize(self, cloud: np.ndarray | torch.Tensor) -> Localization:
        """The map entry matching one preprocessed cloud (P, 3)."""
        cloud = torch.as_tensor(cloud, dtype=torch.float32)
        if cloud.ndim != 2 or cloud.shape[1] != 3:
            raise UalprError(f"a cloud is (P, 3), got {tuple(cloud.shape)}")
        return self.localize_many(cloud[None])[0]

    def localize_many(self, clouds: np.ndarray | torch.Tensor) -> list[Localization]:
        """`localize` for a batch of clouds (N, P, 3)."""
        clouds = torch.as_tensor(clouds, dtype=torch.float32)
        if clouds.ndim != 3 or clouds.shape[2] != 3:
            raise UalprError(f"clouds are (N, P, 3), got {tuple(clouds.shape)}")
        with torch.inference_mode():
            found = self.method.match(self.method.embed(clouds), self.database, 1)
        unc = found.uncertainty if self.score == "native" else found.similarity_uncertainty
        pos = self.database.positions
        out = []
        for i in range(len(clouds)):
            j = int(found.indices[i, 0])
            u = float(unc[i])
            out.append(Localization(
                index=j, path=self.paths[j], northing=float(pos[j, 0]),
                easting=float(pos[j, 1]), uncertainty=u,
                similarity=-float(found.similarity_uncertainty[i]),
                accepted=self.threshold is not None and u <= self.threshold,
                threshold=self.threshold,
            ))
        return out

    # ------------------------------------------------------------------ on disk
    def save(self, directory: str | Path) -> Path:
        """`map.json` (method, runs, paths, positions, threshold) and `descriptors.npz`."""
        directory = Path(directory)
        arrays = {"mean": self.database.mean.cpu().numpy()}
        if self.database.variance is not None:
            arrays["variance"] = self.database.variance.cpu().numpy()
        with atomic_path(directory / DESCRIPTORS) as tmp, open(tmp, "wb") as f:
            np.savez(f, **arrays)
        record = {
            **self.record, "paths": self.paths,
            "positions": self.database.positions.tolist(), "place_radius_m": self.place_radius_m,
            "threshold": self.threshold, "score": self.score, "calibration": self.calibration,
        }
        write_text_atomic(directory / MAP_JSON, json.dumps(record, indent=1) + "\n")
        return directory

    @classmethod
    def load(cls, directory: str | Path, method: Method | None = None,
             device: str = "cpu") -> Localizer:
        """A saved map: the method rebuilt from its recorded runs (or `method`, if given) and
        the stored descriptors, so nothing is embedded again."""
        directory = Path(directory)
        record = _read_json(directory / MAP_JSON, "map")
        if method is None:
            if not record.get("runs"):
                raise UalprError(f"{directory / MAP_JSON}: no run folders recorded; pass the "
                                 "method to Localizer.load")
            method, _ = _build_method(record["method"], record["runs"],
                                      record.get("options"), device)
        elif method.name != record.get("method"):
            raise UalprError(f"{directory}: the map was built with {record.get('method')!r}, "
                             f"not {method.name!r}")
        try:
            with np.load(directory / DESCRIPTORS, allow_pickle=False) as z:
                emb = Embeddings(torch.from_numpy(z["mean"]),
                                 torch.from_numpy(z["variance"]) if "variance" in z else None)
        except (OSError, KeyError, ValueError) as exc:
            raise UalprError(f"{directory / DESCRIPTORS}: cannot read: {exc}") from None
        keep = {k: v for k, v in record.items()
                if k not in ("paths", "positions", "place_radius_m", "threshold", "score",
                             "calibration")}
        loc = cls(method, emb, record["paths"], np.asarray(record["positions"], np.float64),
                  place_radius_m=float(record.get("place_radius_m", 25.0)), record=keep)
        loc.threshold = record.get("threshold")
        loc.score = record.get("score", "native")
        loc.calibration = record.get("calibration")
        return loc


def _build_method(spec: str | Path, runs: Sequence[str | Path],
                  options: Mapping[str, Any] | None, device: str,
                  ) -> tuple[Method, dict[str, Any]]:
    from ualpr.methods import load_method_config

    config = load_method_config(spec)
    merged = {**config.options, **dict(options or {})}
    paths = [Path(r).resolve() for r in runs]
    built = config.cls.from_runs(paths, merged, device=device)
    return built, {"method": config.name, "options": merged, "runs": [str(p) for p in paths]}


def _read_json(path: Path, what: str) -> dict[str, Any]:
    try:
        record = json.loads(path.read_text())
    except OSError as exc:
        raise UalprError(f"{path}: cannot read the {what}: {exc.strerror}") from None
    except ValueError as exc:
        raise UalprError(f"{path}: the {what} is not valid JSON: {exc}") from None
    if not isinstance(record, dict):
        raise UalprError(f"{path}: the {what} must be a JSON object")
    return record

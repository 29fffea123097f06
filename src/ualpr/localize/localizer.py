"""A deployable localiser: raw scans in, top-K places with a calibrated accept / reject out.

    loc = Localizer.from_runs("standard", ["runs/std"])      # weights + input recipe
    loc.set_threshold("cal/threshold.json")                   # from `ualpr calibrate`
    for scan, t, pose in recording:                           # raw (N, 3 | 4) in metres
        hit = loc.localize(scan, yaw=yaw_of(pose), before_s=t - 30, k=5)
        if hit.accepted: add_loop_closure(hit.index, hit.p_correct)
        loc.add(scan, position=xy_of(pose), time_s=t, yaw=yaw_of(pose))   # a growing map

The map is the database of a method (any registered one): its entries' descriptors, embedded
once, with their positions, headings, times and names. Raw scans are made into the network's
clouds by the run's input recipe (`ualpr.data.recipe`, the code that made its training
submaps); `localize_clouds` takes clouds that are already preprocessed (benchmark submaps).
A prediction is accepted when its uncertainty is at most the calibrated threshold; without one
nothing is accepted, since an uncalibrated score says nothing about how often a match is wrong.
Above `exact_limit` eligible entries, `ualpr.evaluation.index.SearchIndex` (unit rows kept
normalised; faiss IVF past `FAISS_ABOVE` when installed) hands the top cosine candidates to the
method's exact scoring; methods that rank otherwise (PPE) or whose answer depends on more than
the query and its top-1 (not `block_safe`) are always matched against every eligible entry.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from ualpr.calibration import Calibration, CorrectnessCurve
from ualpr.data.recipe import InputRecipe
from ualpr.embeddings import Embeddings
from ualpr.errors import UalprError
from ualpr.fileio import read_json
from ualpr.methods.base import Method

# which uncertainty a threshold applies to: the method's own, -cosine, or a verified closure's
Score = Literal["native", "similarity", "verified"]
CANDIDATES = 64  # entries the index hands to the method's exact scoring, at least
FAISS_ABOVE = 50_000  # entries from which the index is faiss IVF (when faiss is installed)


@dataclass(frozen=True)
class Candidate:
    """One of the top-K map entries of a scan, best first."""

    index: int
    name: str
    northing: float
    easting: float
    similarity: float  # (mean member) cosine similarity
    uncertainty_similarity: float  # minus the similarity: a per-candidate uncertainty
    yaw: float | None = None  # T_query_from_candidate's turn the method suggests (Scan Context)


@dataclass(frozen=True)
class Localization:
    """The best map entry for one scan, its uncertainty, and whether to trust it.

    `index` is -1 (and `candidates` empty) when no map entry was eligible (an empty map, or
    every entry inside the exclusion window)."""

    index: int
    path: str  # the entry's name (a submap path, or a scan's name)
    northing: float
    easting: float
    uncertainty: float  # the score the threshold applies to (native or similarity)
    similarity: float  # (mean) cosine similarity of the match
    accepted: bool  # uncertainty <= threshold
    threshold: float | None  # None: not calibrated (or infeasible): nothing is accepted
    p_correct: float | None = None  # calibrated P(correct | uncertainty), None when not fitted
    candidates: tuple[Candidate, ...] = ()

    @property
    def found(self) -> bool:
        return self.index >= 0


NOTHING = Localization(-1, "", math.nan, math.nan, math.nan, math.nan, False, None)


class _Growing:
    """A preallocated array grown geometrically along `axis`: amortised O(1) appends."""

    def __init__(self, shape_after: tuple[int, ...], dtype: Any, axis: int, fill: float,
                 lead: tuple[int, ...] = ()) -> None:
        self.lead, self.tail, self.axis, self.fill = lead, shape_after, axis, fill
        self.data = np.full((*lead, 16, *shape_after), fill, dtype)
        self.n = 0

    def append(self, values: np.ndarray) -> None:
        count = values.shape[self.axis]
        need = self.n + count
        if need > self.data.shape[self.axis]:
            size = max(need, 2 * self.data.shape[self.axis])
            grown = np.full((*self.lead, size, *self.tail), self.fill, self.data.dtype)
            index = (slice(None),) * self.axis + (slice(0, self.n),)
            grown[index] = self.data[index]
            self.data = grown
        index = (slice(None),) * self.axis + (slice(self.n, need),)
        self.data[index] = values
        self.n = need

    def view(self, stop: int | None = None) -> np.ndarray:
        stop = self.n if stop is None else stop
        return self.data[(slice(None),) * self.axis + (slice(0, stop),)]


class Localizer:
    """Localise scans against a map with `method`; accept matches by a calibrated threshold."""

    def __init__(
        self, method: Method, recipe: InputRecipe | None = None, *,
        place_radius_m: float = 25.0, record: Mapping[str, Any] | None = None,
        exact_limit: int = 2048, seed: int = 0,
    ) -> None:
        self.method = method
        self.recipe = recipe
        self.place_radius_m = float(place_radius_m)
        self.record = dict(record or {"method": method.name})
        self.exact_limit = int(exact_limit)
        self.seed = int(seed)
        self.threshold: float | None = None
        self.score: Score = "native"
        self.calibration: dict[str, Any] | None = None
        self.p_correct: CorrectnessCurve | None = None
        self.names: list[str] = []
        self._mean: _Growing | None = None
        self._var: _Growing | None = None
        self._xy = _Growing((2,), np.float64, 0, math.nan)
        self._yaw = _Growing((), np.float64, 0, math.nan)
        self._time = _Growing((), np.float64, 0, math.nan)
        self._pose = _Growing((4, 4), np.float64, 0, math.nan)
        self._time_sorted = True
        self._index: Any = None
        self._scans_seen = 0

    # ------------------------------------------------------------------ building a map
    @classmethod
    def from_runs(
        cls, method: str | Path, runs: Sequence[str | Path],
        database_root: str | Path | None = None, database_paths: Sequence[str] = (),
        positions: np.ndarray | None = None, *, options: Mapping[str, Any] | None = None,
        place_radius_m: float = 25.0, cache_dir: str | Path | None = None,
        device: str = "auto",
    ) -> Localizer:
        """The method `method` (a name or a configs/methods YAML, plus `options`) from its run
        folders, with their input recipe; optionally a first map of the preprocessed submaps
        `database_paths` under `database_root` at `positions` (N, 2)."""
        from ualpr.devices import resolve_device
        from ualpr.methods import load_method_config
        from ualpr.methods.runs import checked_runs, run_recipe

        config = load_method_config(method)
        merged = {**config.options, **dict(options or {})}
        paths = [p.resolve() for p in checked_runs(config.cls, runs)]
        built = config.cls.from_runs(paths, merged, device=resolve_device(device))
        record = {"method": config.name, "options": merged, "runs": [str(p) for p in paths]}
        recipe = built.raw_scan_recipe() if not paths else run_recipe(paths[0])
        loc = cls(built, recipe, place_radius_m=place_radius_m, record=record)
        if database_paths:
            if database_root is None or positions is None:
                raise UalprError("a map of submaps needs database_root and positions")
            loc.add_submaps(database_root, database_paths, positions, cache_dir=cache_dir)
        return loc

    @classmethod
    def from_method(
        cls, method: Method, database_root: str | Path, database_paths: Sequence[str],
        positions: np.ndarray, *, place_radius_m: float = 25.0,
        cache_dir: str | Path | None = None, record: Mapping[str, Any] | None = None,
    ) -> Localizer:
        """A map of the preprocessed submaps `database_paths` under `database_root`."""
        loc = cls(method, None, place_radius_m=place_radius_m, record=record)
        loc.add_submaps(database_root, database_paths, positions, cache_dir=cache_dir)
        return loc

    def add_submaps(self, root: str | Path, paths: Sequence[str], positions: np.ndarray, *,
                    cache_dir: str | Path | None = None) -> None:
        """Add preprocessed benchmark submaps (embedded with the method's submap cache)."""
        positions = np.asarray(positions, np.float64)
        if positions.shape != (len(paths), 2):
            raise UalprError(f"positions must be ({len(paths)}, 2) northing/easting, "
                             f"got {positions.shape}")
        emb = self.method.embed_paths(root, list(paths), cache_dir=cache_dir)
        self.add_embeddings(emb, positions, list(paths))

    def add_embeddings(
        self, embeddings: Embeddings, positions: np.ndarray, names: Sequence[str], *,
        times_s: np.ndarray | None = None, yaws: np.ndarray | None = None,
        poses: np.ndarray | None = None,
    ) -> None:
        """Append N embedded entries (positions (N, 2) northing/easting; times in seconds,
        headings in radians and (4, 4) poses where known)."""
        n = len(embeddings)
        positions = np.asarray(positions, np.float64).reshape(-1, 2)
        if positions.shape[0] != n or len(names) != n:
            raise UalprError(f"{n} descriptors but {len(positions)} positions and "
                             f"{len(names)} names")
        mean = embeddings.mean.detach().float().cpu().numpy()
        if self._mean is None:
            self._mean = _Growing((mean.shape[2],), np.float32, 1, 0.0, (mean.shape[0],))
            if embeddings.variance is not None:
                self._var = _Growing((mean.shape[2],), np.float32, 1, 0.0, (mean.shape[0],))
        elif mean.shape[0] != self._mean.lead[0] or mean.shape[2] != self._mean.tail[0] or \
                (embeddings.variance is None) != (self._var is None):
            raise UalprError(f"descriptors {tuple(mean.shape)} do not match the map's "
                             f"({self._mean.lead[0]}, N, {self._mean.tail[0]})")
        self._mean.append(mean)
        if self._var is not None and embeddings.variance is not None:
            self._var.append(embeddings.variance.detach().float().cpu().numpy())
        self._xy.append(positions)
        times = np.full(n, math.nan) if times_s is None else np.asarray(times_s, np.float64)
        self._yaw.append(np.full(n, math.nan) if yaws is None else np.asarray(yaws, np.float64))
        self._pose.append(np.full((n, 4, 4), math.nan) if poses is None
                          else np.asarray(poses, np.float64).reshape(n, 4, 4))
        before = self._time.view()
        self._time.append(times)
        if len(times) and (np.isnan(times).any() or np.any(np.diff(times) < 0)
                           or (len(before) and times[0] < before[-1])):
            self._time_sorted = False
        self.names.extend(str(x) for x in names)

    def add(self, scan: np.ndarray | None, *, position: Sequence[float], time_s: float = math.nan,
            yaw: float | None = None, pose: np.ndarray | None = None, name: str = "",
            embedding: Embeddings | None = None) -> int:
        """Add one raw scan to the map (or its `embedding`, from `embed_scan`); its index."""
        emb = embedding if embedding is not None else self.embed_scan(scan, yaw=yaw)
        self.add_embeddings(emb, np.asarray(position, np.float64).reshape(1, 2),
                            [name or f"scan_{len(self)}"], times_s=np.array([time_s]),
                            yaws=np.array([math.nan if yaw is None else yaw]),
                            poses=None if pose is None else np.asarray(pose)[None])
        return len(self) - 1

    def __len__(self) -> int:
        return len(self.names)

    @property
    def database(self) -> Embeddings:
        """Every map entry as the method's database (with positions and the place radius)."""
        return self._database(len(self))

    @property
    def positions(self) -> np.ndarray:
        return self._xy.view().copy()

    @property
    def times_s(self) -> np.ndarray:
        return self._time.view().copy()

    @property
    def yaws(self) -> np.ndarray:
        return self._yaw.view().copy()

    @property
    def poses(self) -> np.ndarray:
        return self._pose.view().copy()

    def _database(self, stop: int, rows: np.ndarray | None = None) -> Embeddings:
        if self._mean is None:
            raise UalprError("the map is empty")
        mean = self._mean.view(stop)
        var = None if self._var is None else self._var.view(stop)
        xy = self._xy.view(stop)
        if rows is not None:
            mean, xy = mean[:, rows], xy[rows]
            var = None if var is None else var[:, rows]
        emb = Embeddings(torch.from_numpy(np.ascontiguousarray(mean)),
                         None if var is None else torch.from_numpy(np.ascontiguousarray(var)))
        return emb.with_positions(np.ascontiguousarray(xy), self.place_radius_m)

    # ------------------------------------------------------------------ clouds in
    def embed_scan(self, scan: np.ndarray, *, yaw: float | None = None,
                   where: str = "scan") -> Embeddings:
        """The method's embedding of one raw scan (N, 3 | 4) in metres, via the input recipe."""
        return self.method.embed(torch.from_numpy(self.prepare(scan, yaw=yaw, where=where))[None])

    def prepare(self, scan: np.ndarray, *, yaw: float | None = None,
                where: str = "scan") -> np.ndarray:
        """The network's (P, 3) cloud of a raw scan: the run's input recipe applied, seeded per
        scan so that a run is reproducible."""
        if self.recipe is None:
            raise UalprError(f"{where}: this localiser has no input recipe (built from a method "
                             "alone); use localize_clouds with preprocessed clouds, or from_runs")
        rng = np.random.default_rng([self.seed, self._scans_seen])
        cloud = self.recipe.apply(scan, rng, yaw=yaw, where=where)
        self._scans_seen += 1  # a refused scan does not shift the seeds of those after it
        return cloud

    # ------------------------------------------------------------------ the threshold
    def set_threshold(self, threshold: float | Calibration | str | Path | None,
                      score: Score = "native") -> None:
        """Accept U <= threshold: a number, a `Calibration`, or a `threshold.json` of
        `ualpr calibrate` (which also names the score and the method it was calibrated for,
        and holds the P(correct | U) curve that `Localization.p_correct` reads)."""
        self.calibration = None
        self.p_correct = None
        if isinstance(threshold, (str, Path)):
            record = read_json(Path(threshold), "the threshold file")
            recorded = str(record.get("method", ""))
            from ualpr.methods import method_names

            if recorded in method_names() and recorded != self.method.name:
                raise UalprError(f"{threshold}: calibrated for method {recorded!r}, "
                                 f"not {self.method.name!r}")
            self.calibration = record
            score = record.get("score", "native")
            threshold = record.get("threshold")
            if record.get("p_correct") is not None:
                try:
                    self.p_correct = CorrectnessCurve.from_dict(record["p_correct"])
                except UalprError as exc:
                    raise UalprError(f"{threshold}: p_correct: {exc}") from None
        elif isinstance(threshold, Calibration):
            self.calibration = threshold.to_dict()
            threshold = threshold.threshold
        if score not in ("native", "similarity", "verified"):
            raise UalprError(f"unknown score {score!r}: use 'native', 'similarity' or "
                             "'verified'")
        if threshold is not None and not (isinstance(threshold, (int, float))
                                          and math.isfinite(threshold)):
            raise UalprError(f"the threshold must be a finite number or None, got {threshold!r}")
        self.threshold = None if threshold is None else float(threshold)
        self.score = score

    # ------------------------------------------------------------------ localising
    def localize(self, scan: np.ndarray, *, yaw: float | None = None, k: int = 1,
                 before_s: float | None = None) -> Localization:
        """The map entries matching one raw scan (N, 3 | 4) in metres, best first; only
        entries recorded before `before_s` (seconds) when given (the exclusion window of loop
        closure: a scan always matches its neighbours in time)."""
        return self.query(self.embed_scan(scan, yaw=yaw), k=k, before_s=before_s)[0]

    def localize_clouds(self, clouds: np.ndarray | torch.Tensor, *, k: int = 1,
                        before_s: float | None = None) -> list[Localization]:
        """`localize` for preprocessed clouds (N, P, 3) on the network's scale (benchmark
        submaps, `load_cloud`)."""
        clouds = torch.as_tensor(clouds, dtype=torch.float32)
        if clouds.ndim == 2:
            clouds = clouds[None]
        if clouds.ndim != 3 or clouds.shape[2] != 3:
            raise UalprError(f"clouds are (N, P, 3), got {tuple(clouds.shape)}")
        with torch.inference_mode():
            return self.query(self.method.embed(clouds), k=k, before_s=before_s)

    def eligible(self, before_s: float | None) -> int | np.ndarray:
        """How many of the first entries were recorded before `before_s` (all when None), or,
        for a map not in time order, the indices of those entries."""
        n = len(self)
        if before_s is None:
            return n
        if not math.isfinite(before_s):
            raise UalprError(f"before_s must be a finite time in seconds, got {before_s!r}")
        times = self._time.view()
        if self._time_sorted:
            return int(np.searchsorted(times, before_s, side="left"))
        return np.flatnonzero(times < before_s)

    def query(self, embeddings: Embeddings, *, k: int = 1,
              before_s: float | None = None) -> list[Localization]:
        """Top-k map entries for every embedded query (the core of `localize`)."""
        if k < 1:
            raise UalprError(f"k must be >= 1, got {k}")
        allowed = self.eligible(before_s)
        size = allowed if isinstance(allowed, int) else len(allowed)
        if size == 0:
            return [NOTHING] * len(embeddings)
        rows = None if isinstance(allowed, int) else allowed
        if (size > self.exact_limit and rows is None and self.method.ranks_by_cosine
                and self.method.block_safe):
            return [self._query_indexed(embeddings.select([i]), k, size)
                    for i in range(len(embeddings))]
        database = self._database(size if rows is None else len(self), rows)
        with torch.inference_mode():
            found = self.method.match(embeddings, database, k)
        back = np.arange(size) if rows is None else rows
        return [self._result(found, i, back) for i in range(len(embeddings))]

    def _query_indexed(self, query: Embeddings, k: int, limit: int) -> Localization:
        """Above `exact_limit`: the index's top cosine candidates (the ranking of every method
        that ranks by mean cosine), scored exactly by the method."""
        from ualpr.evaluation.index import SearchIndex

        if self._index is None:
            assert self._mean is not None
            self._index = SearchIndex(self._mean.lead[0], self._mean.tail[0], "auto",
                                      faiss_above=FAISS_ABOVE, seed=self.seed)
        if len(self._index) < len(self):
            assert self._mean is not None
            start = len(self._index)
            self._index.add(torch.from_numpy(self._mean.data[:, start:len(self)]))
        wanted = max(CANDIDATES, 4 * k)
        idx, _ = self._index.search(query.mean, wanted, limit=limit)
        rows = np.sort(idx[0].cpu().numpy())
        database = self._database(len(self), rows)
        with torch.inference_mode():
            found = self.method.match(query, database, k)
        return self._result(found, 0, rows)

    def _result(self, found: Any, i: int, back: np.ndarray) -> Localization:
        """The localisation of query i; a threshold of verified closures accepts none of the
        method's own answers (the verified decision is `ualpr.localize.verified.decide`)."""
        unc = found.similarity_uncertainty if self.score == "similarity" else found.uncertainty
        u = float(unc[i])
        verified = self.score == "verified"
        xy = self._xy.view()
        candidates = []
        yaws = [None] * found.indices.shape[1] if found.yaw is None else found.yaw[i].tolist()
        for j, s, yaw in zip(found.indices[i].tolist(), found.scores[i].tolist(), yaws):
            e = int(back[j])
            candidates.append(Candidate(e, self.names[e], float(xy[e, 0]), float(xy[e, 1]),
                                        float(s), -float(s), yaw))
        best = candidates[0]
        return Localization(
            index=best.index, path=best.name, northing=best.northing, easting=best.easting,
            uncertainty=u, similarity=-float(found.similarity_uncertainty[i]),
            accepted=self.threshold is not None and not verified and u <= self.threshold,
            threshold=self.threshold,
            p_correct=None if verified else self._p_correct(u),
            candidates=tuple(candidates),
        )

    def _p_correct(self, u: float) -> float | None:
        """P(correct): the calibration's curve where fitted, else 1 - U for a method whose
        native uncertainty is P(top-1 wrong) (a learned error model), else unknown."""
        if self.p_correct is not None:
            return float(self.p_correct(u))
        if self.score == "native" and self.method.uncertainty_is_error_probability:
            return 1.0 - u
        return None

    # ------------------------------------------------------------------ on disk
    def save(self, directory: str | Path, *, source: Mapping[str, Any] | None = None) -> Path:
        """A portable map bundle (`ualpr.localize.bundle`): weights, descriptors, poses, recipe,
        threshold, all in `directory`."""
        from ualpr.localize.bundle import save_bundle

        return save_bundle(self, directory, source=source)

    @classmethod
    def load(cls, directory: str | Path, device: str = "auto") -> Localizer:
        """A saved map bundle; nothing is embedded again and nothing outside it is read."""
        from ualpr.localize.bundle import load_bundle

        return load_bundle(directory, cls, device=device)


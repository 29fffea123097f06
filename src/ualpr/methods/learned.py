"""Learned error prediction: one network's retrieval evidence, turned into P(top-1 wrong).

`standard+learned` ranks like Standard and replaces its uncertainty by the probability, from a
small logistic regression (`ualpr.methods.error_model`), that the top-1 is wrong, given the
evidence of the retrieval (`ualpr.methods.evidence`: margins to other places, the spread of the
top-K, how generic the top-1 is, the descriptor norm, ...). No extra network pass: its cost is
Standard's plus two rows of similarities per query. `ensemble+learned` does the same on top of
Deep Ensembles (its member variance becomes one more feature).

The regression must learn the errors the network makes *where it was not trained*, so it never
sees the network's training places, and never a test set:

* **spatial folds** (`folds`, default 2): the training set's area is cut into `folds` strips
  along its longest axis; per fold, the base method is trained again without the strip (and a
  `buffer_m` margin around it), and its retrievals among the strip's runs (each run against
  every other, the cross-run protocol) are the evidence. Each query is also matched once against
  a database with its true places removed (simulated no-match queries), so both error types
  are seen. Cost: `folds` more trainings of the base method, each on about (folds - 1) / folds
  of the data;
* **the training world's in-session sequence** (`insession`): the separate drives of
  `training_queries_<set>_insession.pickle`, which the cross-run network never trained on,
  matched by the in-session protocol with the base method itself (no training).

The evidence rows, their labels and sources are kept in `evidence.npz` beside the model
(`error_model.json`, JSON: loading it never runs code) for the feature ablation.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any, ClassVar

import numpy as np
import torch

from ualpr.data.safe_pickle import TrainingTuple
from ualpr.data.sets import (
    PAPER_POSITIVE_M,
    PAPER_REVISIT_M,
    CrossRunSet,
    InSessionSet,
    Submap,
    TrainingSet,
    stated_radius,
)
from ualpr.embeddings import Embeddings, Matches
from ualpr.errors import ConfigError, UalprError
from ualpr.methods.base import Method, NetworkFactory, TrainRequest, method_class, parse_options
from ualpr.methods.error_model import ERROR_MODEL_JSON, ErrorModel, fit_error_model
from ualpr.methods.evidence import DEFAULT_FEATURES, FEATURES, retrieval_evidence
from ualpr.methods.runs import (
    find_training_set,
    linked_run,
    read_method_json,
    write_method_json,
)

EVIDENCE_NPZ = "evidence.npz"


@dataclass
class LearnedOptions:
    top_k: int = 10  # the top-K the evidence reads
    density_k: int = 5  # nearest other places of the top-1 in its density feature
    batch_size: int = 16


@dataclass
class LearnedTrainOptions:
    folds: int = 2  # spatial folds (base method retrained per fold); 0: none
    # training submaps this close to a held-out strip are left out too: twice the submaps'
    # 25 m crop radius, so no kept submap shares a point with a held-out one
    buffer_m: float = 50.0
    insession: bool = True  # the training world's in-session sequence, if the data have one
    exclude_seconds: float = 90.0  # its in-session protocol (the paper's)
    revisit_m: float = PAPER_REVISIT_M
    clock_hz: float = 1e9  # its timestamps' clock (MulRan layout: nanoseconds)
    c: float = 0.01  # inverse L2 strength of the logistic regression
    features: list[str] = field(default_factory=lambda: list(DEFAULT_FEATURES))
    top_k: int = 10
    density_k: int = 5
    seed: int = 0  # which other run each simulated no-match query is matched against

    def __post_init__(self) -> None:
        if self.folds == 1:
            raise ValueError("folds must be 0 (none) or >= 2")
        unknown = sorted(set(self.features) - set(FEATURES))
        if unknown or not self.features:
            raise ValueError(f"features: unknown {', '.join(unknown) or '(none given)'} "
                             f"(known: {', '.join(FEATURES)})")
        if self.clock_hz <= 0:
            raise ValueError("clock_hz must be > 0")


class LearnedError(Method):
    """A base method's ranking, U = the error model's P(top-1 wrong | retrieval evidence)."""

    name = "standard+learned"
    title = "Standard + learned"
    base_method: ClassVar[str] = "standard"
    teacher_method = "standard"
    Options = LearnedOptions
    TrainOptions = LearnedTrainOptions
    uncertainty_is_error_probability = True
    base_options: ClassVar[dict[str, Any]] = {}  # the base's options (its native U: a feature)

    def __init__(self, base: Method, model: ErrorModel | None, *, top_k: int = 10,
                 density_k: int = 5) -> None:
        super().__init__(base.members, batch_size=base.batch_size, device=base.device,
                         matching_only=not base.members)
        self.base = base
        self.model = model
        self.top_k = top_k
        self.density_k = density_k

    @property
    def stochastic(self) -> bool:
        return self.base.stochastic

    def embed(self, clouds: torch.Tensor) -> Embeddings:
        return self.base.embed(clouds)

    def embed_paths(self, root: str | Path, paths: Sequence[str],
                    cache_dir: str | Path | None = None, desc: str | None = None) -> Embeddings:
        return self.base.embed_paths(root, paths, cache_dir=cache_dir, desc=desc)

    def evidence(self, query: Embeddings, database: Embeddings,
                 k: int) -> tuple[Matches, torch.Tensor]:
        """The base method's top-max(k, top_k) and the evidence rows of its retrieval."""
        found = self.base.match(query, database, max(k, self.top_k))
        rows = retrieval_evidence(query, database, found.indices, found.scores,
                                  found.uncertainty, top_k=self.top_k,
                                  density_k=self.density_k)
        return found, rows

    def match(self, query: Embeddings, database: Embeddings, k: int) -> Matches:
        if self.model is None:
            raise UalprError(f"method {self.name!r} has no error model (train it first)")
        found, rows = self.evidence(query, database, k)
        p = self.model.p_error(rows.numpy(), FEATURES)
        return Matches(indices=found.indices[:, :k], scores=found.scores[:, :k],
                       uncertainty=torch.as_tensor(p, dtype=found.scores.dtype,
                                                   device=found.scores.device),
                       similarity_uncertainty=found.similarity_uncertainty)

    # ------------------------------------------------------------------ building
    @classmethod
    def from_runs(
        cls, runs: Sequence[Path], options: Mapping[str, Any] | None = None,
        device: str | torch.device = "cpu",
    ) -> LearnedError:
        opts = parse_options(LearnedOptions, options, f"method {cls.name!r} options")
        if len(runs) != 1:
            raise ConfigError(f"method {cls.name!r} takes exactly one run folder, got {len(runs)}")
        run = Path(runs[0])
        record = read_method_json(run, cls.name, {"teacher": str})
        base = method_class(cls.base_method).from_runs(
            [linked_run(run, record["teacher"])],
            {**cls.base_options, "batch_size": opts.batch_size}, device=device)
        return cls(base, ErrorModel.load(run / ERROR_MODEL_JSON), top_k=opts.top_k,
                   density_k=opts.density_k)

    @classmethod
    def untrained(cls, make_network: NetworkFactory, size: int = 1) -> LearnedError:
        """Around an untrained base, with a model that weighs every feature alike (run time)."""
        n = len(FEATURES)
        model = ErrorModel(FEATURES, (0.0,) * n, (1.0,) * n, (1.0 / n,) * n, 0.0)
        base = method_class(cls.base_method).untrained(make_network, size)
        for name, value in cls.base_options.items():
            setattr(base, name, value)
        return cls(base, model)

    @classmethod
    def size(cls, options: Mapping[str, Any] | None, train: Mapping[str, Any] | None) -> int:
        return method_class(cls.base_method).size({}, {})

    # ------------------------------------------------------------------ training
    @classmethod
    def train_runs(cls, request: TrainRequest) -> list[Path]:
        opts = parse_options(LearnedTrainOptions, request.method_train,
                             f"method {cls.name!r} train")
        if request.teacher is None:
            raise ConfigError(f"{cls.name} learns the errors of a trained {cls.base_method} "
                              f"run: pass --teacher RUN")
        out = Path(request.out)
        teacher = Path(request.teacher).resolve()
        base_cls = method_class(cls.base_method)
        training = _training_set(request, teacher)
        radius = training_place_radius(request.data, training)
        parts: list[tuple[str, np.ndarray, np.ndarray]] = []
        fold_runs: list[str] = []
        for f, (held, kept) in enumerate(spatial_folds(training, opts.folds, opts.buffer_m)):
            fold_out = out / "folds" / f"fold_{f}"
            runs = _train_fold(base_cls, request, training, kept, fold_out)
            fold_runs.extend(str(r) for r in runs)
            fold = cls(base_cls.from_runs(runs, cls.base_options, device=_device(request)), None,
                       top_k=opts.top_k, density_k=opts.density_k)
            parts += fold_evidence(fold, training, held, opts.seed + f, name=f"fold_{f}",
                                   place_radius_m=radius, progress=request.progress)
        if opts.insession:
            session = _insession_set(request.data, training.name, opts.clock_hz)
            if session is not None:
                base = cls(base_cls.from_runs([teacher], cls.base_options,
                                              device=_device(request)), None,
                           top_k=opts.top_k, density_k=opts.density_k)
                parts.append(insession_evidence(base, session, opts.exclude_seconds,
                                                opts.revisit_m, progress=request.progress))
        if not parts:
            raise UalprError(f"{cls.name}: no evidence to learn from (folds: 0 and no "
                             f"in-session sequence of {training.name!r} in {request.data})")
        rows = np.concatenate([p[1] for p in parts])
        wrong = np.concatenate([p[2] for p in parts])
        source = np.concatenate([np.full(len(p[1]), p[0]) for p in parts])
        counts = {s: {"rows": int((source == s).sum()), "wrong": int(wrong[source == s].sum())}
                  for s in dict.fromkeys(source.tolist())}
        model = fit_error_model(rows, wrong, FEATURES, opts.features, opts.c,
                                info={"sources": counts})
        out.mkdir(parents=True, exist_ok=True)
        np.savez(out / EVIDENCE_NPZ, evidence=rows, wrong=wrong, source=source.astype(str),
                 features=np.array(FEATURES))
        model.save(out / ERROR_MODEL_JSON)
        write_method_json(out, {"method": cls.name, "base": cls.base_method,
                                "teacher": str(teacher), "fold_runs": fold_runs,
                                "sources": counts})
        return [out]


class EnsembleLearned(LearnedError):
    """Deep Ensembles' ranking, U = P(top-1 wrong) from its evidence and member variance."""

    name = "ensemble+learned"
    title = "Ensemble + learned"
    base_method = "ensemble"
    teacher_method = "ensemble"
    base_options: ClassVar[dict[str, Any]] = {"uncertainty": "variance"}


# --------------------------------------------------------------------------- evidence sets
class EvidenceRecorder:
    """A matcher for the protocols that records each retrieval's evidence and returns, as the
    uncertainty, the row number of that evidence: the protocol's table then says which rows
    were its answers (a redone match leaves its first rows unused) and whether each was right."""

    def __init__(self, method: LearnedError) -> None:
        self.method = method
        self.rows: list[torch.Tensor] = []
        self.count = 0

    def __call__(self, query: Embeddings, database: Embeddings, k: int) -> Matches:
        found, rows = self.method.evidence(query, database, k)
        ids = torch.arange(self.count, self.count + len(rows), dtype=torch.float64)
        self.rows.append(rows)
        self.count += len(rows)
        return Matches(found.indices[:, :k], found.scores[:, :k], ids,
                       found.similarity_uncertainty)

    def table_rows(self, ids: np.ndarray) -> np.ndarray:
        every = torch.cat(self.rows).numpy() if self.rows else np.zeros((0, len(FEATURES)))
        return every[np.asarray(ids).astype(np.int64)]


def spatial_folds(training: TrainingSet, folds: int, buffer_m: float,
                  ) -> list[tuple[np.ndarray, np.ndarray]]:
    """(held-out, kept) tuple ids per fold: equal-count strips along the positions' principal
    axis; kept = the tuples farther than `buffer_m` from every held-out one."""
    if folds == 0:
        return []
    ids = np.array(sorted(training.tuples), np.int64)
    xy = np.array([training.tuples[i].position for i in ids], np.float64).reshape(-1, 2)
    centred = xy - xy.mean(axis=0)
    axis = np.linalg.svd(centred, full_matrices=False)[2][0] if len(xy) > 1 else np.ones(2)
    order = np.argsort(centred @ axis, kind="stable")
    from scipy.spatial import cKDTree

    out = []
    for part in np.array_split(order, folds):
        held = np.zeros(len(ids), bool)
        held[part] = True
        dist, _ = cKDTree(xy[held]).query(xy, k=1)
        kept = ~held & (dist > buffer_m)
        out.append((ids[held], ids[kept]))
    return out


def _training_set(request: TrainRequest, teacher: Path) -> TrainingSet:
    """The tuples the base network trained on: the training config's, else the teacher's."""
    if request.config is not None:
        from ualpr.training import load_config
        from ualpr.training.trainer import open_training_set

        return open_training_set(load_config(request.config), request.data)
    return find_training_set(request.data, teacher)


def _device(request: TrainRequest) -> str:
    from ualpr.devices import resolve_device

    return str(resolve_device(request.device or "auto"))


def _train_fold(base_cls: type[Method], request: TrainRequest, training: TrainingSet,
                kept: np.ndarray, out: Path) -> list[Path]:
    """Train the base method on the `kept` tuples only (positives and negatives among them)."""
    from ualpr.data.formats import write_training_pickle
    from ualpr.training import load_config

    if request.config is None:
        raise ConfigError("this method trains its fold networks: pass --config "
                          "(a training config)")
    if len(kept) < 8:
        raise UalprError(f"a spatial fold keeps only {len(kept)} training submaps; use fewer "
                         "folds or a smaller buffer_m")
    new_id = {int(old): new for new, old in enumerate(kept)}

    def remap(values: np.ndarray) -> np.ndarray:
        return np.array(sorted(new_id[int(v)] for v in values if int(v) in new_id), np.int64)

    tuples = {}
    for old, new in new_id.items():
        t = training.tuples[old]
        tuples[new] = TrainingTuple(new, t.timestamp, t.rel_scan_filepath,
                                    remap(t.positives), remap(t.non_negatives),
                                    np.asarray(t.position, np.float64).copy())
    out.mkdir(parents=True, exist_ok=True)
    pickle_path = out / "training_tuples.pickle"
    write_training_pickle(pickle_path, tuples)
    cfg = load_config(request.config)
    data_dir = Path(request.data).resolve()
    root = Path(training.root).resolve()
    data = cfg.data.model_copy(update={"training_set": str(pickle_path.resolve()),
                                       "root": str(root.relative_to(data_dir))
                                       if root.is_relative_to(data_dir) else str(root)})
    config_path = out / "train_config.yaml"
    from ualpr.fileio import write_text_atomic

    write_text_atomic(config_path, cfg.model_copy(update={"data": data}).to_yaml())
    fold_request = TrainRequest(data=data_dir, out=out / "run", config=config_path,
                                teacher=None, seed=request.seed, resume=request.resume,
                                device=request.device, progress=request.progress)
    return base_cls.train_runs(fold_request)


def _run_of(path: str) -> str:
    """A submap's run: the folder above its submap folder (`<env>/<run>/<submaps>/<file>`)."""
    parts = PurePosixPath(path).parts
    return "/".join(parts[:-2]) if len(parts) > 2 else "/".join(parts[:-1])


def held_out_set(training: TrainingSet, held: np.ndarray, name: str,
                 place_radius_m: float) -> CrossRunSet:
    """The held-out tuples as a cross-run set: one run per recording, positives within
    `place_radius_m` (the training world's own cross-run radius)."""
    from ualpr.data.build import build_cross_run_set

    by_run: dict[str, list[Submap]] = {}
    for i in held:
        t = training.tuples[int(i)]
        by_run.setdefault(_run_of(t.rel_scan_filepath), []).append(
            Submap(t.rel_scan_filepath, float(t.position[0]), float(t.position[1])))
    return build_cross_run_set(name, training.root, [by_run[r] for r in sorted(by_run)],
                               positive_m=place_radius_m)


def training_place_radius(data: str | Path, training: TrainingSet) -> float:
    """The cross-run place radius of the training world: its test set's, as the benchmark
    folder states it, else the paper's."""
    return stated_radius(Path(data), training.name) or PAPER_POSITIVE_M


def fold_evidence(method: LearnedError, training: TrainingSet, held: np.ndarray, seed: int,
                  name: str, place_radius_m: float, progress: bool = False,
                  ) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """Evidence of a fold's held-out strip: the cross-run protocol among its runs, and each
    query once against another run without the query's true places (always wrong); places
    are `place_radius_m` wide."""
    from ualpr.evaluation.protocols import evaluate_cross_run

    radius = place_radius_m
    s = held_out_set(training, held, name, radius)
    if s.num_runs < 2:
        return []
    paths = s.paths()
    emb = method.embed_paths(s.root, paths,
                             desc=f"{method.name} {name} embeds its held-out strip"
                             if progress else None)
    recorder = EvidenceRecorder(method)
    table = evaluate_cross_run(s, emb, paths, matcher=recorder)
    out = [(f"{name}/cross_run", recorder.table_rows(table.uncertainty), ~table.correct)]
    row = {p: i for i, p in enumerate(paths)}
    rng = np.random.default_rng(seed)
    no_match = EvidenceRecorder(method)
    for n, run in enumerate(s.queries):
        others = [m for m in range(s.num_runs) if m != n]
        db_xy = [np.array([[e.northing, e.easting] for e in r]) for r in s.database]
        for q in run:
            m = int(rng.choice(others))
            far = np.hypot(*(db_xy[m] - [q.northing, q.easting]).T) > radius
            if far.sum() < 2:
                continue
            db_rows = [row[s.database[m][j].path] for j in np.flatnonzero(far)]
            database = emb.select(db_rows).with_positions(db_xy[m][far], radius)
            no_match(emb.select([row[q.path]]), database, 1)
    if no_match.rows:
        rows = torch.cat(no_match.rows).numpy()
        out.append((f"{name}/no_match", rows, np.ones(len(rows), bool)))
    return out


def _insession_set(data: str | Path, training_set: str, clock_hz: float) -> InSessionSet | None:
    """The training world's in-session drives (`training_queries_<set>_insession.pickle`)."""
    from ualpr.data.sets import load_training_set

    path = Path(data) / f"training_queries_{training_set}_insession.pickle"
    if not path.is_file():
        return None
    tuples = load_training_set(path)
    scans = sorted((Submap(t.rel_scan_filepath, float(t.position[0]), float(t.position[1]),
                           t.timestamp / clock_hz) for t in tuples.tuples.values()),
                   key=lambda s: s.timestamp)
    return InSessionSet(f"{training_set}_insession", Path(tuples.root), scans)


def insession_evidence(method: LearnedError, s: InSessionSet, exclude_s: float,
                       revisit_m: float, progress: bool = False,
                       ) -> tuple[str, np.ndarray, np.ndarray]:
    """Evidence of the in-session protocol on one sequence (no-match queries included)."""
    from ualpr.evaluation.protocols import evaluate_insession

    paths = s.paths()
    emb = method.embed_paths(s.root, paths,
                             desc=f"{method.name} embeds {s.name}" if progress else None)
    recorder = EvidenceRecorder(method)
    table = evaluate_insession(s, emb, paths, matcher=recorder, exclude_s=exclude_s,
                               revisit_m=revisit_m, exact_database=True)
    return (f"{s.name}/insession", recorder.table_rows(table.uncertainty), ~table.correct)


def read_evidence(run: str | Path) -> dict[str, np.ndarray]:
    """The training evidence a learned run kept (`evidence.npz`), without pickle."""
    from ualpr.errors import DataFormatError

    path = Path(run) / EVIDENCE_NPZ
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in ("evidence", "wrong", "source", "features")}
    except (OSError, KeyError, ValueError) as exc:
        raise DataFormatError(f"{path}: not a learned run's evidence ({exc})") from None


__all__ = ["EnsembleLearned", "EvidenceRecorder", "LearnedError", "fold_evidence",
           "held_out_set", "insession_evidence", "read_evidence", "spatial_folds"]

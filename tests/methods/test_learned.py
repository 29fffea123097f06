"""standard+learned: the evidence against a brute-force loop, the error model against
scikit-learn and through JSON, and training that never reads a test set."""

from __future__ import annotations

import json
import math
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
import yaml
from methods_toy import TinyNet

from ualpr.data.sets import load_training_set
from ualpr.embeddings import Embeddings, Matches
from ualpr.errors import DataFormatError, UalprError
from ualpr.evaluation.retrieval import cosine_topk, mean_cosine_match
from ualpr.methods.base import Method, TrainRequest
from ualpr.methods.error_model import ERROR_MODEL_JSON, ErrorModel, fit_error_model
from ualpr.methods.evidence import FEATURES, retrieval_evidence
from ualpr.methods.learned import LearnedError, read_evidence, spatial_folds
from ualpr.methods.standard import Standard

REPO = Path(__file__).resolve().parents[2]


# --------------------------------------------------------------------------- the evidence
def _brute_force(q: np.ndarray, d: np.ndarray, pos: np.ndarray, radius: float, top_k: int,
                 density_k: int, native: float) -> dict[str, float]:
    """Every feature of one query, by plain loops over the database."""
    def unit(x: np.ndarray) -> np.ndarray:
        return x / np.linalg.norm(x, axis=-1, keepdims=True)

    members = q.shape[0]
    sim = [sum(float(unit(q[m]) @ unit(d[m, j])) for m in range(members)) / members
           for j in range(d.shape[1])]
    order = sorted(range(len(sim)), key=lambda j: (-sim[j], j))
    top = order[:top_k]
    s = [sim[j] for j in top]
    t1 = top[0]
    others = [j for j in range(len(sim)) if math.dist(pos[j], pos[t1]) > radius]
    s2 = max((sim[j] for j in others), default=-1.0)
    own = sorted((sum(float(unit(d[m, t1]) @ unit(d[m, j])) for m in range(members)) / members
                  for j in others), reverse=True)[:density_k]
    density = float(np.mean(own)) if own else -1.0
    own_all = [sum(float(unit(d[m, t1]) @ unit(d[m, j])) for m in range(members)) / members
               for j in others]
    nearest = max(own_all, default=-1.0)
    above = sum(v > sim[t1] for v in own_all)
    rest = s[1:]
    std = float(np.std(rest)) if rest else 0.0
    w = [max(v, 0.0) for v in s]
    w = w if sum(w) > 0 else [1.0] * len(s)
    mean = [sum(wi * pos[j][a] for wi, j in zip(w, top)) / sum(w) for a in (0, 1)]
    spread = math.sqrt(sum(wi * ((pos[j][0] - mean[0]) ** 2 + (pos[j][1] - mean[1]) ** 2)
                           for wi, j in zip(w, top)) / sum(w))
    norms_db = [np.mean([math.log(np.linalg.norm(d[m, j])) for m in range(members)])
                for j in range(d.shape[1])]
    log_norm = np.mean([math.log(np.linalg.norm(q[m])) for m in range(members)])
    return {
        "s1": s[0], "margin": s[0] - s2, "ratio": s2 / s[0] if s[0] > 0 else 1.0,
        "gap_to_mean": s[0] - float(np.mean(rest)) if rest else 0.0, "topk_std": std,
        "zscore": -(s[0] - float(np.mean(rest))) / max(std, 1e-6) if rest else 0.0,
        "spread": spread / radius,
        "agreement": sum(math.dist(pos[j], pos[t1]) <= radius for j in top) / len(top),
        "top1_density": density, "s1_over_density": s[0] - density,
        "s1_over_nearest": s[0] - nearest, "reciprocal_rank": math.log1p(above),
        "log_norm": log_norm - float(np.median(norms_db)), "native": native,
    }


@pytest.mark.parametrize("members", [1, 3])
def test_evidence_equals_a_brute_force_loop(members: int) -> None:
    g = torch.Generator().manual_seed(members)
    q = torch.randn(members, 7, 12, generator=g, dtype=torch.float64)
    d = torch.randn(members, 40, 12, generator=g, dtype=torch.float64) * torch.rand(
        1, 40, 1, generator=g, dtype=torch.float64).add(0.5)
    d[:, 5] = q[:, 0] * 3.0  # one exact match, far from the rest
    pos = torch.rand(40, 2, generator=g, dtype=torch.float64) * 100
    pos[30:] = pos[0]  # a crowded place: entries the radius joins
    db = Embeddings(d, positions=pos, place_radius_m=12.0)
    idx, sc = cosine_topk(q, d, 10)
    native = torch.linspace(-1, 1, 7, dtype=torch.float64)
    got = retrieval_evidence(Embeddings(q), db, idx, sc, native, top_k=8, density_k=4)
    assert got.shape == (7, len(FEATURES)) and got.dtype == torch.float64
    for i in range(7):
        want = _brute_force(q[:, i].numpy(), d.numpy(), pos.numpy(), 12.0, 8, 4,
                            float(native[i]))
        for j, name in enumerate(FEATURES):
            assert float(got[i, j]) == pytest.approx(want[name], rel=1e-9, abs=1e-9), name


def test_evidence_without_other_places_or_positions() -> None:
    q = torch.randn(1, 2, 6, dtype=torch.float64)
    d = torch.randn(1, 3, 6, dtype=torch.float64)
    pos = torch.zeros(3, 2, dtype=torch.float64)  # one place only
    idx, sc = cosine_topk(q, d, 3)
    got = retrieval_evidence(Embeddings(q), Embeddings(d, positions=pos, place_radius_m=5.0),
                             idx, sc, -sc[:, 0])
    col = {n: got[:, i] for i, n in enumerate(FEATURES)}
    assert torch.equal(col["top1_density"], torch.full((2,), -1.0, dtype=torch.float64))
    assert torch.allclose(col["margin"], sc[:, 0].double() + 1.0)
    assert torch.isfinite(got).all()
    with pytest.raises(UalprError, match="positions"):
        retrieval_evidence(Embeddings(q), Embeddings(d), idx, sc, -sc[:, 0])


# --------------------------------------------------------------------------- the error model
def test_error_model_is_sklearns_logistic_regression_and_round_trips(tmp_path: Path) -> None:
    from sklearn.linear_model import LogisticRegression

    rng = np.random.default_rng(0)
    x = rng.normal(size=(300, len(FEATURES))) * rng.uniform(0.1, 5, len(FEATURES))
    x[:, FEATURES.index("native")] = 2.0  # constant: scale 1, no effect
    wrong = (x[:, 0] + rng.normal(size=300) > 0).astype(int)
    chosen = ["s1", "margin", "native"]
    model = fit_error_model(x, wrong, FEATURES, chosen, c=0.5)
    cols = [FEATURES.index(f) for f in chosen]
    z = (x[:, cols] - x[:, cols].mean(0)) / np.where(x[:, cols].std(0) > 0, x[:, cols].std(0), 1)
    want = LogisticRegression(C=0.5, max_iter=1000).fit(z, wrong).predict_proba(z)[:, 1]
    np.testing.assert_allclose(model.p_error(x, FEATURES), want, rtol=1e-9, atol=1e-12)
    path = tmp_path / ERROR_MODEL_JSON
    model.save(path)
    assert json.loads(path.read_text())["format"] == "ualpr-error-model"
    again = ErrorModel.load(path)
    np.testing.assert_array_equal(again.p_error(x, FEATURES), model.p_error(x, FEATURES))
    # evidence in another column order: the model reads its features by name
    perm = list(reversed(FEATURES))
    shuffled = x[:, [FEATURES.index(f) for f in perm]]
    np.testing.assert_allclose(again.p_error(shuffled, perm), want, rtol=1e-9, atol=1e-12)


def test_standards_native_feature_is_dropped_as_a_copy_of_s1() -> None:
    """Standard's native U is -s1 exactly: fitting both would only halve the regulariser's
    hold on the similarity, so the model leaves `native` out (and says so); a native U that
    is not -s1 (an ensemble's member variance) stays."""
    rng = np.random.default_rng(3)
    x = rng.normal(size=(200, len(FEATURES)))
    x[:, FEATURES.index("native")] = -x[:, FEATURES.index("s1")]
    wrong = (x[:, 0] + rng.normal(size=200) > 0).astype(int)
    model = fit_error_model(x, wrong, FEATURES, ["s1", "top1_density", "native"])
    assert model.features == ("s1", "top1_density") and model.info["dropped"] == ["native"]
    x[:, FEATURES.index("native")] = rng.normal(size=200)
    model = fit_error_model(x, wrong, FEATURES, ["s1", "top1_density", "native"])
    assert model.features == ("s1", "top1_density", "native") and "dropped" not in model.info


def test_damaged_error_models_are_refused_on_one_line(tmp_path: Path) -> None:
    path = tmp_path / ERROR_MODEL_JSON
    good = ErrorModel(("s1",), (0.0,), (1.0,), (2.0,), 0.5).to_dict()
    for change in ({"format": "other"}, {"version": 9}, {"coef": ["x"]},
                   {"scale": [0.0]}, {"mean": [1.0, 2.0]}, {"intercept": None}):
        path.write_text(json.dumps({**good, **change}))
        with pytest.raises(DataFormatError) as info:
            ErrorModel.load(path)
        assert str(path) in str(info.value) and "\n" not in str(info.value)
    path.write_bytes(b"\x80\x04\x95 pickle")
    with pytest.raises(UalprError, match=str(path)):
        ErrorModel.load(path)
    with pytest.raises(UalprError, match="both right and wrong"):
        fit_error_model(np.zeros((4, len(FEATURES))), np.ones(4), FEATURES)


# --------------------------------------------------------------------------- training
class _Copied(Method):
    """A stand-in base: `train_runs` records the tuples it was given; its network is a seeded
    TinyNet, so fold runs differ from the teacher as retrained networks do."""

    name = "test_learned_base"
    Options = dict  # unused: from_runs takes no options here
    TrainOptions = dict

    def match(self, query: Embeddings, database: Embeddings, k: int) -> Matches:
        return mean_cosine_match(query, database, k)

    @classmethod
    def from_runs(cls, runs: Sequence[Path], options: Mapping[str, Any] | None = None,
                  device: str | torch.device = "cpu") -> _Copied:
        seed = int(json.loads((Path(runs[0]) / "seed.json").read_text()))
        return cls([TinyNet(dim=8, seed=seed)])

    @classmethod
    def train_runs(cls, request: TrainRequest) -> list[Path]:
        from ualpr.training import load_config
        from ualpr.training.trainer import open_training_set

        training = open_training_set(load_config(request.config), request.data)
        out = Path(request.out)
        out.mkdir(parents=True)
        (out / "seed.json").write_text(str(len(training)))
        (out / "paths.json").write_text(json.dumps(
            sorted(t.rel_scan_filepath for t in training.tuples.values())))
        return [out]

    @classmethod
    def untrained(cls, make_network: Any, size: int = 1) -> _Copied:
        return cls([make_network(0)])


class _Learned(LearnedError):
    name = "test_learned_base+learned"
    base_method = "test_learned_base"
    teacher_method = "test_learned_base"


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A smoke town with a training in-session drive and a test one."""
    from ualpr.cli import main

    tmp = tmp_path_factory.mktemp("learned")
    cfg = yaml.safe_load((REPO / "configs/worlds/smoke.yaml").read_text())
    env = cfg["environments"][0]
    env["insession"].update(train_sequences=1, test_sequences=1)
    env["cross_run"].update(train_spacing_m=6)
    cfg["environments"] = [env]
    (tmp / "world.yaml").write_text(yaml.safe_dump(cfg))
    assert main(["generate", "--config", str(tmp / "world.yaml"), "--out",
                 str(tmp / "data"), "--no-progress"]) == 0
    train = yaml.safe_load((REPO / "configs/train/minkloc3d_smoke.yaml").read_text())
    train["data"]["training_set"] = env["name"]
    (tmp / "train.yaml").write_text(yaml.safe_dump(train))
    teacher = tmp / "teacher"
    teacher.mkdir()
    (teacher / "seed.json").write_text("7")
    return tmp


def _train(world: Path, data: Path, out: Path) -> Path:
    request = TrainRequest(data=data, out=out, config=world / "train.yaml",
                           method_train={"folds": 2, "buffer_m": 20.0},
                           teacher=world / "teacher", progress=False)
    return _Learned.train_runs(request)[0]


def test_training_learns_from_folds_and_the_training_drive_only(world: Path) -> None:
    data = world / "data"
    run = _train(world, data, world / "full")
    info = json.loads((run / ERROR_MODEL_JSON).read_text())["info"]["sources"]
    assert set(info) == {"fold_0/cross_run", "fold_0/no_match", "fold_1/cross_run",
                         "fold_1/no_match", "smoke_town_insession/insession"}
    assert all(v["wrong"] == v["rows"] for k, v in info.items() if k.endswith("no_match"))
    kept = read_evidence(run)
    assert kept["evidence"].shape == (sum(v["rows"] for v in info.values()), len(FEATURES))
    # each fold network trained without its strip and the buffer around it
    training = load_training_set(data / "training_queries_smoke_town.pickle")
    folds = spatial_folds(training, 2, 20.0)
    for f, (held, keep) in enumerate(folds):
        trained = json.loads((run / f"folds/fold_{f}/run/paths.json").read_text())
        assert trained == sorted(training.tuples[int(i)].rel_scan_filepath for i in keep)
        xy = np.array([training.tuples[int(i)].position for i in held])
        for i in keep:
            assert np.hypot(*(xy - training.tuples[int(i)].position).T).min() > 20.0
    assert sorted(np.concatenate([h for h, _ in folds]).tolist()) == sorted(training.tuples)
    # and it evaluates: U is a probability, ranking is the base's
    method = _Learned.from_runs([run])
    from ualpr.data.sets import find_evaluation_sets
    from ualpr.methods.evaluate import evaluate_method

    s = find_evaluation_sets(data, ["smoke_town_02"])[0]
    result = evaluate_method(method, s)
    assert 0 <= result.table.uncertainty.min() <= result.table.uncertainty.max() <= 1
    assert 0 <= result.summary["ece"] <= 100


def test_no_test_set_information_reaches_training(world: Path) -> None:
    """Without any test set in the folder (evaluation pickles and the test drive deleted), the
    error model is the same to the last bit."""
    bare = world / "bare"
    shutil.copytree(world / "data", bare)
    for p in bare.glob("*_evaluation_*.pickle"):
        p.unlink()
    shutil.rmtree(bare / "smoke_town_02")
    for run in (bare / "smoke_town").iterdir():  # the cross-run test submaps (Oxford layout)
        shutil.rmtree(run / "pointcloud_20m")
        (run / "pointcloud_locations_20m.csv").unlink()
    full = world / "full" / ERROR_MODEL_JSON
    if not full.is_file():
        _train(world, world / "data", world / "full")
    again = _train(world, bare, world / "again") / ERROR_MODEL_JSON
    a, b = json.loads(full.read_text()), json.loads(again.read_text())
    assert a == b


def test_a_localizer_reads_p_correct_off_the_error_model() -> None:
    import ualpr
    from ualpr.data.recipe import InputRecipe

    model = ErrorModel(FEATURES, (0.0,) * len(FEATURES), (1.0,) * len(FEATURES),
                       tuple(1.0 if f == "margin" else 0.0 for f in FEATURES), -0.3)
    method = LearnedError(Standard([TinyNet(dim=8, seed=1)]), model)
    loc = ualpr.Localizer(method, InputRecipe())
    g = torch.Generator().manual_seed(0)
    clouds = torch.rand(6, 64, 3, generator=g) * 2 - 1
    emb = method.embed(clouds)
    xy = np.arange(12.0).reshape(6, 2) * 40
    loc.add_embeddings(emb.select([0, 1, 2, 3, 4]), xy[:5], [f"s{i}" for i in range(5)])
    hit = loc.query(emb.select([5]), k=3)[0]
    want = method.match(emb.select([5]), emb.select([0, 1, 2, 3, 4]).with_positions(
        xy[:5], 25.0), 3)
    assert hit.uncertainty == pytest.approx(float(want.uncertainty[0]), rel=1e-6)
    assert hit.p_correct == pytest.approx(1.0 - hit.uncertainty)
    assert 0.0 < hit.uncertainty < 1.0


def test_ensemble_learned_reads_the_member_variance_as_its_native_feature() -> None:
    from ualpr.evaluation.retrieval import member_similarities
    from ualpr.methods import method_class

    method = method_class("ensemble+learned").untrained(
        lambda seed, **_: TinyNet(dim=8, seed=seed), 3)
    assert len(method.members) == 3 and method.uncertainty_is_error_probability
    g = torch.Generator().manual_seed(2)
    emb = method.embed(torch.rand(9, 64, 3, generator=g) * 2 - 1)
    db = emb.select(list(range(6))).with_positions(np.arange(12.0).reshape(6, 2) * 30, 25.0)
    found, rows = method.evidence(emb.select([6, 7, 8]), db, 2)
    variance = member_similarities(emb.select([6, 7, 8]).mean, db.mean,
                                   found.indices[:, 0]).var(dim=0, correction=0)
    np.testing.assert_allclose(rows[:, FEATURES.index("native")].numpy(), variance.numpy(),
                               rtol=1e-6, atol=1e-9)
    u = method.match(emb.select([6, 7, 8]), db, 2).uncertainty
    assert ((u > 0) & (u < 1)).all()

"""The distilled ensemble: one network with M heads, matched as the ensemble it learned."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
import yaml
from methods_toy import TinyNet, clouds

from ualpr.data.formats import write_pointnetvlad_bin, write_training_pickle
from ualpr.data.safe_pickle import TrainingTuple
from ualpr.embeddings import Embeddings
from ualpr.errors import ConfigError, UalprError
from ualpr.evaluation.retrieval import mean_cosine_match
from ualpr.methods import TrainRequest, method_class
from ualpr.methods.distilled import (
    DistilledEnsemble,
    DistilledTrainOptions,
    MultiHeadNetwork,
    distillation_loss,
    load_student,
    train_distilled,
)


def _trained_heads(heads: int = 3, dim: int = 16) -> MultiHeadNetwork:
    """A student whose heads differ (random outer weights instead of the zero start)."""
    net = MultiHeadNetwork(TinyNet(dim), dim, heads, hidden=8)
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for h in net.heads:
            h.outer.weight.copy_(torch.randn(h.outer.weight.shape, generator=g))
    return net.eval()


def test_output_cosine_is_the_mean_cosine_over_heads() -> None:
    net = _trained_heads()
    with torch.no_grad():
        a, b = net(clouds(4, seed=0)), net(clouds(5, seed=1))
        da, db = net.net(clouds(4, seed=0)), net.net(clouds(5, seed=1))
    assert torch.allclose(a.norm(dim=-1), torch.ones(4), atol=1e-6)
    expected = torch.zeros(4, 5)
    for h in net.heads:  # an independent loop over heads and pairs
        for i in range(4):
            for j in range(5):
                expected[i, j] += F.cosine_similarity(h(da[i]), h(db[j]), dim=0) / 3
    assert torch.allclose(a @ b.T, expected, atol=1e-5)


def test_an_untrained_student_is_its_network() -> None:
    net = MultiHeadNetwork(TinyNet(16), 16, heads=4).eval()
    x = clouds(3)
    with torch.no_grad():
        d = F.normalize(net.net(x), dim=-1)
        out = net(x).reshape(3, 4, 16) * 2  # sqrt(4) undoes the scale
    for m in range(4):
        assert torch.allclose(out[:, m], d, atol=1e-6)


def test_unpack_gives_the_per_head_descriptors() -> None:
    net = _trained_heads()
    with torch.no_grad():
        flat = net(clouds(6))
        per_head = net.per_head(net.net(clouds(6)))
    split = Embeddings(flat).unpack(3)
    assert split.mean.shape == (3, 6, 16)
    assert torch.allclose(F.normalize(split.mean, dim=-1), per_head, atol=1e-6)
    with pytest.raises(ValueError, match="expected"):
        Embeddings(flat[:, :47]).unpack(3)


@pytest.mark.parametrize("uncertainty", ["similarity", "variance"])
def test_matching_is_the_ensemble_matcher_on_the_heads(uncertainty: str) -> None:
    net = _trained_heads()
    method = DistilledEnsemble([net], uncertainty=uncertainty)
    q, db = method.embed(clouds(5, seed=2)), method.embed(clouds(9, seed=3))
    got = method.match(q, db, k=4)
    with torch.no_grad():
        per_q, per_db = net.per_head(net.net(clouds(5, seed=2))), net.per_head(
            net.net(clouds(9, seed=3)))
    want = mean_cosine_match(Embeddings(per_q), Embeddings(per_db), 4, uncertainty=uncertainty)
    assert torch.equal(got.indices, want.indices)
    assert torch.allclose(got.scores, want.scores, atol=1e-5)
    assert torch.allclose(got.uncertainty, want.uncertainty, atol=1e-5)
    assert torch.allclose(got.similarity_uncertainty, want.similarity_uncertainty, atol=1e-5)


def test_variance_needs_two_heads() -> None:
    with pytest.raises(ConfigError, match="2 heads"):
        DistilledEnsemble([MultiHeadNetwork(TinyNet(16), 16, heads=1)], uncertainty="variance")


def test_distillation_loss_against_a_loop() -> None:
    g = torch.Generator().manual_seed(0)
    heads, targets = torch.randn(3, 4, 8, generator=g), torch.randn(3, 4, 8, generator=g)
    loop = np.mean([1 - float(torch.dot(F.normalize(heads[m, b], dim=0),
                                        F.normalize(targets[m, b], dim=0)))
                    for m in range(3) for b in range(4)])
    assert float(distillation_loss(heads, targets)) == pytest.approx(loop, abs=1e-6)
    assert float(distillation_loss(targets * 2.5, targets)) == pytest.approx(0, abs=1e-6)


def test_size_is_the_number_of_heads_and_options_are_checked() -> None:
    cls = method_class("distilled")
    assert cls.size({}, {}) == 5 and cls.size({}, {"heads": 3}) == 3
    assert cls.teacher_method == "ensemble"
    with pytest.raises(ConfigError, match="heads"):
        cls.size({}, {"heads": 0})
    with pytest.raises(ConfigError, match="unknown option"):
        cls.size({}, {"head": 3})


# --------------------------------------------------------------------------- training
REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def ensemble_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> tuple[Path, Path]:
    """A data folder with a training set and an ensemble folder of 3 TinyNet member runs."""
    import ualpr.methods.distilled as distilled

    data = tmp_path / "data"
    rng = np.random.default_rng(0)
    tuples = {}
    for i in range(10):
        rel = f"env/pointcloud/{i:03d}.bin"
        (data / rel).parent.mkdir(parents=True, exist_ok=True)
        write_pointnetvlad_bin(data / rel, rng.uniform(-1, 1, (4096, 3)))
        tuples[i] = TrainingTuple(id=i, timestamp=1000 + i, rel_scan_filepath=rel,
                                  positives=np.array([(i + 1) % 10], np.int64),
                                  non_negatives=np.arange(10, dtype=np.int64),
                                  position=np.array([0.0, float(i)]))
    write_training_pickle(data / "training_queries_env.pickle", tuples)
    cfg = yaml.safe_load((REPO / "configs/train/minkloc3d_smoke.yaml").read_text())
    cfg["data"]["training_set"] = "env"
    ensemble = tmp_path / "ensemble"
    nets = {}
    for m in range(3):
        run = ensemble / f"member_{m}"
        run.mkdir(parents=True)
        (run / "config.yaml").write_text(yaml.safe_dump(cfg))
        nets[str(run.resolve())] = TinyNet(16, seed=m)
    monkeypatch.setattr(distilled, "load_network",
                        lambda p: _copy(nets[str(Path(p).resolve())]))
    return data, ensemble


def _copy(net: torch.nn.Module) -> torch.nn.Module:
    import copy

    return copy.deepcopy(net).eval()


def _request(data: Path, ensemble: Path, out: Path, **train) -> tuple[TrainRequest, object]:
    opts = DistilledTrainOptions(**{"heads": 3, "epochs": 3, "batch_size": 4, "hidden": 8,
                                    **train})
    return TrainRequest(data=data, out=out, teacher=ensemble, progress=False), opts


def test_training_moves_each_head_towards_its_member(ensemble_run, tmp_path: Path) -> None:
    data, ensemble = ensemble_run
    request, opts = _request(data, ensemble, tmp_path / "run", epochs=6, lr=3e-2)
    train_distilled(request, opts)
    record = json.loads((tmp_path / "run" / "method.json").read_text())
    losses = [e["loss"] for e in record["log"]]
    assert record["complete"] and len(losses) == 6
    assert losses[-1] < 0.7 * losses[0]
    student = load_student(tmp_path / "run")
    members = [TinyNet(16, seed=m).eval() for m in range(3)]
    x = clouds(8, points=64, seed=5)
    with torch.no_grad():
        heads = student.per_head(student.net(x))
        cos = torch.stack([F.cosine_similarity(heads[h], members[m](x), dim=-1).mean()
                           for h in range(3) for m in range(3)]).reshape(3, 3)
    # head m is closest to member m, not to another member
    assert torch.equal(cos.argmax(dim=1), torch.arange(3))


def test_resume_continues_to_the_same_student(ensemble_run, tmp_path: Path) -> None:
    data, ensemble = ensemble_run
    request, opts = _request(data, ensemble, tmp_path / "full")
    train_distilled(request, opts)
    request, short = _request(data, ensemble, tmp_path / "resumed", epochs=1)
    train_distilled(request, short)
    request.resume = True
    train_distilled(request, opts)
    a, b = load_student(tmp_path / "full"), load_student(tmp_path / "resumed")
    for (name, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items()):
        assert torch.equal(x, y), name


def test_a_teacher_that_is_not_an_ensemble_is_refused(ensemble_run, tmp_path: Path) -> None:
    data, ensemble = ensemble_run
    request, opts = _request(data, ensemble / "member_0", tmp_path / "run")
    with pytest.raises(UalprError, match="not an ensemble run"):
        train_distilled(request, opts)
    request, opts = _request(data, ensemble, tmp_path / "run2", heads=4)
    with pytest.raises(ConfigError, match="fewer than the 4 heads"):
        train_distilled(request, opts)
    with pytest.raises(ConfigError, match="--teacher"):
        DistilledEnsemble.train_runs(TrainRequest(data=data, out=tmp_path / "run3"))

"""Training-free scores against direct numpy computations on small hand-made data."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from methods_toy import TinyNet, clouds

from ualpr.data.build import build_cross_run_set
from ualpr.data.sets import InSessionSet, Submap
from ualpr.embeddings import Embeddings, Matches
from ualpr.errors import UalprError
from ualpr.evaluation.protocols import ProtocolOptions, evaluate_insession
from ualpr.evaluation.retrieval import mean_cosine_match
from ualpr.methods import method_class
from ualpr.methods.base import TrainRequest
from ualpr.methods.scores import training_free_match


def numpy_sims(q: np.ndarray, d: np.ndarray) -> np.ndarray:
    """(M, Nq, L), (M, Nd, L) -> (Nq, Nd) mean member cosine, float64."""
    qn = q / np.linalg.norm(q, axis=-1, keepdims=True)
    dn = d / np.linalg.norm(d, axis=-1, keepdims=True)
    return np.einsum("mql,mnl->qn", qn, dn) / q.shape[0]


def numpy_scores(q: np.ndarray, d: np.ndarray, xy: np.ndarray, top_k: int, radius: float,
                 ) -> dict[str, np.ndarray]:
    """Each score, one query at a time, the way the docs define it."""
    sims = numpy_sims(q, d)
    out: dict[str, list[float]] = {"spread": [], "margin": [], "ratio": [], "zscore": []}
    for row in sims:
        order = np.argsort(-row, kind="stable")[:top_k]
        s = row[order]
        w = np.maximum(s, 0)
        w = w if w.sum() > 0 else np.ones_like(w)
        p = xy[order]
        centre = (w[:, None] * p).sum(0) / w.sum()
        out["spread"].append(np.sqrt((w * ((p - centre) ** 2).sum(1)).sum() / w.sum()))
        far = np.linalg.norm(xy - xy[order[0]], axis=1) > radius
        s2 = row[far].max() if far.any() else -1.0
        out["margin"].append(-(s[0] - s2))
        out["ratio"].append(s2 / s[0] if s[0] > 0 else 1.0)
        rest = s[1:]
        out["zscore"].append(-(s[0] - rest.mean()) / max(rest.std(), 1e-6) if len(rest) else 0.0)
    return {key: np.array(v) for key, v in out.items()}


@pytest.fixture
def toy() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(3)
    members, nd, nq, dim = 2, 40, 7, 8
    xy = rng.uniform(0, 200, (nd, 2))
    d = rng.normal(size=(members, nd, dim))
    q = d[:, rng.choice(nd, nq)] + 0.7 * rng.normal(size=(members, nq, dim))
    return q, d, xy


@pytest.mark.parametrize("score", ["spread", "margin", "ratio", "zscore"])
def test_each_score_matches_numpy(toy, score: str) -> None:
    q, d, xy = toy
    database = Embeddings(torch.from_numpy(d).float()).with_positions(xy, 30.0)
    query = Embeddings(torch.from_numpy(q).float())
    got = training_free_match(query, database, 5, score, top_k=6)
    want = numpy_scores(q, d, xy, top_k=6, radius=30.0)[score]
    np.testing.assert_allclose(got.uncertainty.numpy(), want, rtol=1e-5, atol=1e-5)
    # the ranking and the similarity-based score are Standard's / Ensemble's
    base = mean_cosine_match(query, database, 5)
    assert torch.equal(got.indices, base.indices)
    assert got.indices.shape == (7, 5)
    torch.testing.assert_close(got.similarity_uncertainty, base.similarity_uncertainty)


def test_option_radius_overrides_the_databases() -> None:
    rng = np.random.default_rng(0)
    d = rng.normal(size=(1, 30, 6))
    q = d[:, :4] + 0.5 * rng.normal(size=(1, 4, 6))
    xy = rng.uniform(0, 100, (30, 2))
    database = Embeddings(torch.from_numpy(d)).with_positions(xy, 5.0)
    got = training_free_match(Embeddings(torch.from_numpy(q)), database, 3, "margin",
                              place_radius_m=40.0)
    want = numpy_scores(q, d, xy, 10, 40.0)["margin"]
    np.testing.assert_allclose(got.uncertainty.numpy(), want, rtol=1e-6)
    assert not np.allclose(want, numpy_scores(q, d, xy, 10, 5.0)["margin"])


def test_hand_made_places() -> None:
    """Three entries at one place, one far away: exact values by hand."""
    d = torch.tensor([[1.0, 0.0], [0.8, 0.6], [0.6, 0.8], [0.0, 1.0]])
    xy = np.array([[0.0, 0.0], [3.0, 4.0], [0.0, 0.0], [100.0, 0.0]])
    database = Embeddings(d).with_positions(xy, 10.0)
    query = Embeddings(torch.tensor([[1.0, 0.0]]))
    # similarities 1, 0.8, 0.6, 0; second place = entry 3 (100 m away), s2 = 0
    margin = training_free_match(query, database, 2, "margin", top_k=3)
    assert margin.uncertainty.item() == pytest.approx(-1.0)
    assert training_free_match(query, database, 2, "ratio", top_k=3).uncertainty.item() == 0.0
    # spread over the top-3: weights 1, .8, .6 at (0,0), (3,4), (0,0)
    w = np.array([1.0, 0.8, 0.6])
    p = xy[:3]
    c = (w[:, None] * p).sum(0) / w.sum()
    want = np.sqrt((w * ((p - c) ** 2).sum(1)).sum() / w.sum())
    spread = training_free_match(query, database, 2, "spread", top_k=3)
    assert spread.uncertainty.item() == pytest.approx(want)
    z = training_free_match(query, database, 2, "zscore", top_k=3).uncertainty.item()
    assert z == pytest.approx(-(1.0 - 0.7) / 0.1)


def test_no_other_place_and_tiny_databases() -> None:
    d = torch.tensor([[1.0, 0.0], [0.9, 0.1]])
    database = Embeddings(d).with_positions(np.zeros((2, 2)), 10.0)
    query = Embeddings(torch.tensor([[1.0, 0.0]]))
    # every entry is the top-1's place: s2 = -1, the lowest cosine
    assert training_free_match(query, database, 1, "margin").uncertainty.item() == \
        pytest.approx(-2.0)
    assert training_free_match(query, database, 1, "spread").uncertainty.item() == 0.0
    one = Embeddings(d[:1]).with_positions(np.zeros((1, 2)), 10.0)
    assert training_free_match(query, one, 5, "zscore").uncertainty.item() == 0.0
    assert training_free_match(query, one, 5, "spread").indices.shape == (1, 1)


def test_positions_and_radius_are_required() -> None:
    d = Embeddings(torch.eye(3))
    q = Embeddings(torch.eye(3)[:1])
    with pytest.raises(UalprError, match="positions"):
        training_free_match(q, d, 1, "spread")
    with pytest.raises(UalprError, match="place radius"):
        training_free_match(q, Embeddings(torch.eye(3), positions=torch.zeros(3, 2)), 1,
                            "margin")
    with pytest.raises(UalprError, match="unknown"):
        training_free_match(q, d, 1, "entropy")
    # zscore needs no positions
    training_free_match(q, d, 1, "zscore", top_k=3)


def test_embeddings_carry_positions_through_select() -> None:
    e = Embeddings(torch.randn(2, 5, 3)).with_positions(np.arange(10.0).reshape(5, 2), 7.0)
    sub = e.select([4, 1])
    assert sub.positions.tolist() == [[8.0, 9.0], [2.0, 3.0]] and sub.place_radius_m == 7.0
    with pytest.raises(ValueError, match="positions"):
        Embeddings(torch.randn(5, 3), positions=torch.zeros(4, 2))


def test_cross_run_protocol_gives_the_database_run_positions() -> None:
    rng = np.random.default_rng(1)
    runs = [[Submap(f"r{r}/{i}.bin", float(i * 10 + r), 0.0) for i in range(12)]
            for r in range(3)]
    s = build_cross_run_set("toy", Path("."), runs)
    paths = s.paths()
    emb = Embeddings(torch.from_numpy(rng.normal(size=(len(paths), 4))).float())
    seen: list[tuple[np.ndarray, float | None, bool]] = []

    def spy(query: Embeddings, database: Embeddings, k: int) -> Matches:
        seen.append((database.positions.numpy(), database.place_radius_m,
                     query.positions is None))
        return mean_cosine_match(query, database, k)

    ProtocolOptions(positive_m=20.0).run(s, emb, paths, spy)
    runs_xy = [np.array([[e.northing, e.easting] for e in run]) for run in s.database]
    assert seen and all(any(np.array_equal(p, xy) for xy in runs_xy) for p, _, _ in seen)
    assert {r for _, r, _ in seen} == {20.0} and all(q for _, _, q in seen)


def test_insession_matches_each_query_against_its_exact_database() -> None:
    rng = np.random.default_rng(2)
    n = 90
    t = np.arange(n) * 5.0
    xy = np.stack([40 * np.cos(t / 60), 40 * np.sin(t / 60)], 1)
    scans = [Submap(f"S/{i}.npy", float(a), float(b), float(ti))
             for i, ((a, b), ti) in enumerate(zip(xy, t, strict=True))]
    desc = rng.normal(size=(1, n, 6)) + np.cumsum(rng.normal(size=(1, n, 6)), axis=1) / 3
    emb = Embeddings(torch.from_numpy(desc).float())
    paths = [sc.path for sc in scans]
    method = method_class("standard+margin").untrained(lambda seed, **kw: TinyNet(seed=seed))
    assert not method.block_safe  # its margin reads the second place, not the top-1 only
    table = evaluate_insession(InSessionSet("S", Path("."), scans), emb, paths, method.match,
                               exclude_s=60.0, revisit_m=10.0, exact_database=True)
    sizes = np.searchsorted(t, t - 60.0, side="left")
    for row, qi in enumerate(table.query_index):
        c = sizes[qi]
        want = numpy_scores(desc[:, qi:qi + 1].astype(np.float32), desc[:, :c].astype(np.float32),
                            xy[:c], 10, 10.0)["margin"][0]
        assert table.uncertainty[row] == pytest.approx(want, abs=1e-5)


def test_the_methods_wrap_a_standard_network() -> None:
    cls = method_class("standard+spread")
    m = cls.untrained(lambda seed, **kw: TinyNet(seed=seed))
    emb = m.embed(clouds(6))
    db = emb.with_positions(np.arange(12.0).reshape(6, 2) * 10, 25.0)
    got = m.match(emb.select([0, 1]), db, 3)
    d = emb.mean.double().numpy()
    want = numpy_scores(d[:, :2], d, db.positions.numpy(), 10, 25.0)["spread"]
    np.testing.assert_allclose(got.uncertainty.numpy(), want, rtol=1e-5)
    assert cls.train_runs(TrainRequest(data=Path("."), out=Path("x"),
                                       teacher=Path("runs/std"))) == [Path("runs/std")]

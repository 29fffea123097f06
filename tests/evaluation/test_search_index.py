"""SearchIndex: exact search against a brute-force loop and cosine_topk; growth, limit, kinds."""

from __future__ import annotations

import sys

import numpy as np
import pytest
import torch

from ualpr.errors import UalprError
from ualpr.evaluation.index import SearchIndex, default_nlist
from ualpr.evaluation.retrieval import cosine_topk


def _brute(query: np.ndarray, database: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean member cosine by a plain loop in float64; ties to the lowest database index."""
    m, nq, _ = query.shape
    nd = database.shape[1]
    sim = np.zeros((nq, nd))
    for i in range(nq):
        for j in range(nd):
            for member in range(m):
                a, b = query[member, i].astype(np.float64), database[member, j].astype(np.float64)
                na, nb = np.linalg.norm(a), np.linalg.norm(b)
                sim[i, j] += a @ b / (na * nb) if na and nb else 0.0
    sim /= m  # after the sum, so exactly tied sums stay tied
    order = np.array([sorted(range(nd), key=lambda j, r=row: (-r[j], j))[:k] for row in sim])
    order = order.reshape(nq, min(k, nd))
    return order, np.take_along_axis(sim, order, axis=1)


def _tied(m: int, n: int, length: int, seed: int) -> np.ndarray:
    """Entries of four +-1 values (every cosine an exact multiple of 1/4) and duplicated rows."""
    rng = np.random.default_rng(seed)
    x = np.zeros((m, n, length), dtype=np.float32)
    for i in range(m):
        for j in range(n):
            x[i, j, rng.choice(length, 4, replace=False)] = rng.choice([-1.0, 1.0], 4)
    x[:, n // 2 :] = x[:, : n - n // 2]
    return x


def _clustered(n: int, dim: int, centres: int, noise: float, seed: int) -> np.ndarray:
    """(n, dim) unit vectors around `centres` random unit centres."""
    rng = np.random.default_rng(seed)
    c = rng.standard_normal((centres, dim))
    c /= np.linalg.norm(c, axis=1, keepdims=True)
    e = rng.standard_normal((n, dim)) / np.sqrt(dim)
    x = c[rng.integers(0, centres, n)] + noise * e
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


@pytest.mark.parametrize("m", [1, 3])
@pytest.mark.parametrize("data", ["tied", "random"])
def test_exact_matches_brute_force_loop(m: int, data: str) -> None:
    if data == "tied":
        query, database = _tied(m, 6, 6, seed=1), _tied(m, 25, 6, seed=2)
    else:
        rng = np.random.default_rng(0)
        query = rng.normal(size=(m, 6, 8)).astype(np.float32)
        database = rng.normal(size=(m, 25, 8)).astype(np.float32) * rng.uniform(0.1, 5, (m, 25, 1))
    index = SearchIndex(m, query.shape[2], "exact")
    index.add(torch.from_numpy(database if m > 1 else database[0]))
    assert len(index) == 25 and index.kind_in_use == "exact"
    for k in (1, 4, 25, 40):
        idx, scores = index.search(torch.from_numpy(query), k)
        ref_idx, ref_scores = _brute(query, database, k)
        assert idx.dtype == torch.long and scores.dtype == torch.float32
        np.testing.assert_array_equal(idx.numpy(), ref_idx)
        np.testing.assert_allclose(scores.numpy(), ref_scores, atol=1e-6)


@pytest.mark.parametrize("m", [1, 3])
def test_exact_equals_cosine_topk_and_growing_adds_equal_one_add(m: int) -> None:
    rng = np.random.default_rng(5)
    database = torch.from_numpy(rng.normal(size=(m, 3000, 16)).astype(np.float32))
    query = torch.from_numpy(rng.normal(size=(m, 40, 16)).astype(np.float32))
    ref_idx, ref_scores = cosine_topk(query, database, 10)

    one, grown = SearchIndex(m, 16, "exact"), SearchIndex(m, 16, "exact")
    one.add(database)
    for begin, end in [(0, 1), (1, 2), (2, 700), (700, 701), (701, 2999), (2999, 3000)]:
        grown.add(database[:, begin:end])
    grown.add(database[:, :0])  # an empty add is a no-op
    assert len(one) == len(grown) == 3000
    for index in (one, grown):
        idx, scores = index.search(query, 10)
        assert torch.equal(idx, ref_idx) and torch.equal(scores, ref_scores)


@pytest.mark.parametrize("m", [1, 3])
def test_limit_searches_the_prefix(m: int) -> None:
    query, database = torch.from_numpy(_tied(m, 8, 6, 3)), torch.from_numpy(_tied(m, 60, 6, 4))
    index = SearchIndex(m, 6, "auto")
    index.add(database)
    for limit in (1, 5, 33, 60, 1000):
        idx, scores = index.search(query, 7, limit=limit)
        ref_idx, ref_scores = cosine_topk(query, database[:, :limit], 7)
        assert torch.equal(idx, ref_idx) and torch.equal(scores, ref_scores)
        assert int(idx.max()) < limit
    idx, scores = index.search(query, 7, limit=0)
    assert idx.shape == scores.shape == (8, 0) and idx.dtype == torch.long
    idx, scores = SearchIndex(m, 6).search(query, 3)  # an empty map
    assert idx.shape == (8, 0)
    idx, _ = index.search(query, 100)  # k > n
    assert idx.shape == (8, 60) and sorted(idx[0].tolist()) == list(range(60))
    idx, _ = index.search(query[:, :0], 3)  # no queries
    assert idx.shape == (0, 3)


def test_bad_input_is_refused() -> None:
    index = SearchIndex(3, 8, "exact")
    with pytest.raises(ValueError, match=r"do not fit this index \(members=3, dim=8\)"):
        index.add(torch.randn(10, 8))  # (n, L) means M = 1
    with pytest.raises(ValueError, match="do not fit"):
        index.add(torch.randn(3, 10, 7))
    with pytest.raises(ValueError, match=r"must be \(M, N, L\) or \(N, L\)"):
        index.add(torch.randn(8))
    with pytest.raises(ValueError, match="NaN or inf"):
        index.add(torch.full((3, 2, 8), float("nan")))
    assert len(index) == 0  # nothing refused was stored
    index.add(torch.randn(3, 10, 8))
    with pytest.raises(ValueError, match="query descriptors"):
        index.search(torch.randn(2, 4, 8), 1)
    with pytest.raises(ValueError, match="NaN or inf"):
        index.search(torch.full((3, 1, 8), float("inf")), 1)
    with pytest.raises(ValueError, match="k must"):
        index.search(torch.randn(3, 1, 8), 0)
    with pytest.raises(ValueError, match="limit must"):
        index.search(torch.randn(3, 1, 8), 1, limit=-1)
    with pytest.raises(ValueError, match="unknown index kind"):
        SearchIndex(1, 8, "hnsw")
    with pytest.raises(ValueError, match="members and dim"):
        SearchIndex(0, 8)
    with pytest.raises(ValueError, match="nprobe must"):
        SearchIndex(1, 8, nprobe=0)


@pytest.mark.parametrize("kind", ["faiss-flat", "faiss-ivf"])
def test_missing_faiss_gives_user_error(monkeypatch: pytest.MonkeyPatch, kind: str) -> None:
    monkeypatch.setitem(sys.modules, "faiss", None)  # makes `import faiss` raise ImportError
    with pytest.raises(UalprError, match=r"pip install 'ualpr\[faiss\]'"):
        SearchIndex(1, 4, kind)
    auto = SearchIndex(1, 4, "auto", faiss_above=3)  # auto stays exact without faiss
    auto.add(torch.randn(10, 4))
    assert auto.kind_in_use == "exact" and auto.search(torch.randn(2, 4), 3)[0].shape == (2, 3)


@pytest.mark.parametrize("m", [1, 3])
def test_faiss_flat_equals_exact(m: int) -> None:
    pytest.importorskip("faiss")
    rng = np.random.default_rng(6)
    database = torch.from_numpy(rng.normal(size=(m, 2000, 16)).astype(np.float32))
    query = torch.from_numpy(rng.normal(size=(m, 30, 16)).astype(np.float32))
    exact, flat = SearchIndex(m, 16, "exact"), SearchIndex(m, 16, "faiss-flat")
    exact.add(database)
    flat.add(database[:, :1500])
    flat.search(query, 1)  # builds the faiss index; later adds go into it directly
    flat.add(database[:, 1500:])
    assert flat.kind_in_use == "faiss-flat" and len(flat) == 2000
    for limit in (None, 700):
        idx, scores = exact.search(query, 10, limit=limit)
        f_idx, f_scores = flat.search(query, 10, limit=limit)
        torch.testing.assert_close(f_scores, scores, atol=1e-5, rtol=0)
        distinct = torch.ones_like(scores, dtype=torch.bool)  # no tie with a neighbour
        gaps = (scores[:, 1:] - scores[:, :-1]).abs() > 1e-5
        distinct[:, 1:] &= gaps
        distinct[:, :-1] &= gaps
        assert torch.equal(f_idx[distinct], idx[distinct])


def test_faiss_ivf_recall_and_auto_switch() -> None:
    pytest.importorskip("faiss")
    n, dim = 20_000, 32
    database = torch.from_numpy(_clustered(n, dim, centres=400, noise=0.6, seed=7))
    pick = np.random.default_rng(8).choice(n, 200, replace=False)
    noise = torch.from_numpy(_clustered(200, dim, 1, 1.0, seed=9)) * 0.3
    query = database[pick] + noise
    exact = SearchIndex(1, dim, "exact")
    exact.add(database)
    truth, _ = exact.search(query, 10)

    index = SearchIndex(1, dim, "auto", faiss_above=15_000, seed=0)
    index.add(database[:15_000])
    assert index.kind_in_use == "exact"  # up to faiss_above entries
    idx, _ = index.search(query, 10)
    assert torch.equal(idx, exact.search(query, 10, limit=15_000)[0])
    index.add(database[15_000:19_000])
    assert index.kind_in_use == "faiss-ivf" and index.nlist is None  # trains at the next search
    index.search(query[:1], 10)
    assert index.nlist == default_nlist(19_000) and index.nprobe is not None
    index.add(database[19_000:])  # added to the trained IVF index directly
    idx, scores = index.search(query, 10)
    recall = np.mean([len(set(a) & set(b)) for a, b in zip(idx.tolist(), truth.tolist())]) / 10
    assert recall >= 0.95, recall
    assert (scores[:, :-1] >= scores[:, 1:]).all()  # best first

    # A limit at most faiss_above is served exactly under "auto"; beyond, by IVF (ids < limit).
    assert torch.equal(index.search(query, 10, limit=900)[0],
                       exact.search(query, 10, limit=900)[0])
    idx, _ = index.search(query, 10, limit=17_000)
    assert idx.shape == (200, 10) and int(idx.max()) < 17_000 and int(idx.min()) >= 0

    # Deterministic for a fixed seed: the same adds and searches give the same answers.
    again = SearchIndex(1, dim, "faiss-ivf", seed=0)
    again.add(database[:19_000])
    again.search(query[:1], 10)
    again.add(database[19_000:])
    same, same_scores = again.search(query, 10)
    first, first_scores = index.search(query, 10)
    assert torch.equal(same, first) and torch.equal(same_scores, first_scores)


def test_faiss_ivf_needs_enough_entries_for_its_nlist() -> None:
    pytest.importorskip("faiss")
    index = SearchIndex(1, 4, "faiss-ivf", nlist=50)
    index.add(torch.randn(20, 4))
    with pytest.raises(ValueError, match="nlist=50"):
        index.search(torch.randn(1, 4), 1)


def test_faiss_ivf_rows_short_of_k_fall_back_to_an_exact_scan() -> None:
    pytest.importorskip("faiss")
    database = torch.from_numpy(_clustered(2000, 16, centres=40, noise=0.5, seed=10))
    query = database[:50] + 0.05
    exact = SearchIndex(1, 16, "exact")
    exact.add(database)
    index = SearchIndex(1, 16, "faiss-ivf", nlist=40, nprobe=1)  # one cell of ~50 entries
    index.add(database)
    for limit, k in ((30, 10), (None, 200)):  # a visited cell holds fewer than k ids < limit
        idx, scores = index.search(query, k, limit=limit)
        ref_idx, ref_scores = exact.search(query, k, limit=limit)
        assert idx.shape == ref_idx.shape and int(idx.min()) >= 0
        torch.testing.assert_close(scores, ref_scores, atol=1e-5, rtol=0)
    idx, scores = index.search(query, 5)  # a full cell: IVF's answer, with exact's scores
    assert idx.shape == (50, 5) and int(idx.min()) >= 0
    ref = [[float(database[j] @ (query[i] / query[i].norm())) for j in row]
           for i, row in enumerate(idx.tolist())]
    torch.testing.assert_close(scores, torch.tensor(ref), atol=1e-5, rtol=0)

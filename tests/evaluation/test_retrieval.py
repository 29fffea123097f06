"""Chunked exact cosine top-k against a brute-force numpy ranking; faiss; the default matcher."""

from __future__ import annotations

import sys

import numpy as np
import pytest
import torch

from ualpr.embeddings import Embeddings
from ualpr.errors import UalprError
from ualpr.evaluation.retrieval import cosine_topk, mean_cosine_match, member_similarities


def _brute(query: np.ndarray, database: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """float64 mean member cosine, stable argsort: ties go to the lowest database index."""
    q = query / np.linalg.norm(query, axis=-1, keepdims=True)
    d = database / np.linalg.norm(database, axis=-1, keepdims=True)
    sim = np.mean([q[m] @ d[m].T for m in range(q.shape[0])], axis=0)
    order = np.argsort(-sim, axis=1, kind="stable")[:, :k]
    return order, np.take_along_axis(sim, order, axis=1)


def _tied(m: int, n: int, length: int, seed: int) -> np.ndarray:
    """Vectors with four entries of +-1 (norm 2), so every cosine is an exact multiple of 1/4 and
    tied scores are exactly equal in any summation order; plus duplicated rows."""
    rng = np.random.default_rng(seed)
    x = np.zeros((m, n, length), dtype=np.float32)
    for i in range(m):
        for j in range(n):
            x[i, j, rng.choice(length, 4, replace=False)] = rng.choice([-1.0, 1.0], 4)
    x[:, n // 2 :] = x[:, : n - n // 2]  # duplicates: exact ties between different indices
    return x


@pytest.mark.parametrize("m", [1, 5])
@pytest.mark.parametrize("chunk_size", [3, 4096])
@pytest.mark.parametrize("k", [1, 4, 50])
def test_exact_topk_matches_brute_force_with_ties(m: int, chunk_size: int, k: int) -> None:
    query, database = _tied(m, 10, 6, seed=1), _tied(m, 20, 6, seed=2)
    idx, scores = cosine_topk(torch.from_numpy(query), torch.from_numpy(database), k, chunk_size)
    ref_idx, ref_scores = _brute(query.astype(np.float64), database.astype(np.float64), k)
    assert idx.dtype == torch.long and idx.shape == (10, min(k, 20))
    np.testing.assert_array_equal(idx.numpy(), ref_idx)
    np.testing.assert_allclose(scores.numpy(), ref_scores, atol=1e-6)


@pytest.mark.parametrize("m", [1, 5])
def test_exact_topk_random_and_2d_input(m: int) -> None:
    rng = np.random.default_rng(0)
    query = rng.normal(size=(m, 37, 16)).astype(np.float32)
    database = rng.normal(size=(m, 53, 16)).astype(np.float32) * rng.uniform(0.1, 5, (m, 53, 1))
    idx, scores = cosine_topk(torch.from_numpy(query), torch.from_numpy(database), 7, chunk_size=8)
    ref_idx, ref_scores = _brute(query.astype(np.float64), database.astype(np.float64), 7)
    np.testing.assert_array_equal(idx.numpy(), ref_idx)
    np.testing.assert_allclose(scores.numpy(), ref_scores, atol=1e-5)
    if m == 1:
        idx2, scores2 = cosine_topk(torch.from_numpy(query[0]), torch.from_numpy(database[0]), 7)
        assert torch.equal(idx2, idx) and torch.allclose(scores2, scores)


def test_all_equal_scores_keep_lowest_indices() -> None:
    query, database = torch.ones(4, 3), torch.ones(100, 3)
    idx, scores = cosine_topk(query, database, 5, chunk_size=2)
    assert idx.tolist() == [[0, 1, 2, 3, 4]] * 4
    assert torch.allclose(scores, torch.ones(4, 5))
    # Zero descriptors score 0 against everything instead of NaN.
    idx, scores = cosine_topk(torch.zeros(1, 3), database, 3)
    assert idx.tolist() == [[0, 1, 2]] and scores.abs().max() == 0


def test_faiss_backend_matches_exact() -> None:
    pytest.importorskip("faiss")
    rng = np.random.default_rng(3)
    query = torch.from_numpy(rng.normal(size=(5, 40, 32)).astype(np.float32))
    database = torch.from_numpy(rng.normal(size=(5, 300, 32)).astype(np.float32))
    idx, scores = cosine_topk(query, database, 10)
    f_idx, f_scores = cosine_topk(query, database, 10, backend="faiss")
    assert torch.equal(idx, f_idx)
    assert torch.allclose(scores, f_scores, atol=1e-5)
    f_idx, _ = cosine_topk(query, database[:, :4], 10, backend="faiss")  # k > Nd
    assert f_idx.shape == (40, 4)


def test_faiss_missing_gives_user_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "faiss", None)  # makes `import faiss` raise ImportError
    with pytest.raises(UalprError, match=r"pip install 'ualpr\[faiss\]'"):
        cosine_topk(torch.ones(2, 3), torch.ones(4, 3), 1, backend="faiss")


def test_invalid_arguments() -> None:
    q, d = torch.randn(2, 5, 8), torch.randn(2, 6, 8)
    with pytest.raises(ValueError, match="differ"):
        cosine_topk(q, torch.randn(3, 6, 8), 1)
    with pytest.raises(ValueError, match="differ"):
        cosine_topk(q, torch.randn(2, 6, 7), 1)
    with pytest.raises(ValueError, match="k must"):
        cosine_topk(q, d, 0)
    with pytest.raises(ValueError, match="empty"):
        cosine_topk(q, d[:, :0], 1)
    with pytest.raises(ValueError, match="NaN"):
        cosine_topk(q, d * float("nan"), 1)
    with pytest.raises(ValueError, match="backend"):
        cosine_topk(q, d, 1, backend="annoy")  # type: ignore[arg-type]


def test_mean_cosine_match_uncertainties() -> None:
    rng = np.random.default_rng(4)
    query = torch.from_numpy(rng.normal(size=(5, 12, 16)).astype(np.float32))
    database = torch.from_numpy(rng.normal(size=(5, 30, 16)).astype(np.float32))
    matches = mean_cosine_match(Embeddings(query), Embeddings(database), k=3)
    ref_idx, ref_scores = _brute(query.double().numpy(), database.double().numpy(), 3)
    np.testing.assert_array_equal(matches.indices.numpy(), ref_idx)
    assert torch.allclose(matches.uncertainty, -matches.scores[:, 0])
    assert torch.allclose(matches.similarity_uncertainty, -matches.scores[:, 0])

    var = mean_cosine_match(Embeddings(query), Embeddings(database), k=3, uncertainty="variance")
    qn = query.double().numpy() / np.linalg.norm(query.double().numpy(), axis=-1, keepdims=True)
    dn = database.double().numpy()
    dn = dn / np.linalg.norm(dn, axis=-1, keepdims=True)
    per_member = np.einsum("mnl,mnl->mn", qn, dn[:, ref_idx[:, 0]])
    np.testing.assert_allclose(var.uncertainty.numpy(), per_member.var(axis=0), atol=1e-6)
    np.testing.assert_allclose(per_member.mean(axis=0), ref_scores[:, 0], atol=1e-6)
    assert torch.allclose(var.similarity_uncertainty, matches.similarity_uncertainty)
    sims = member_similarities(query, database, matches.indices[:, 0])
    assert torch.allclose(sims.mean(0), matches.scores[:, 0], atol=1e-6)

    with pytest.raises(ValueError, match="2 members"):
        mean_cosine_match(Embeddings(query[:1]), Embeddings(database[:1]), 1, "variance")
    with pytest.raises(ValueError, match="unknown uncertainty"):
        mean_cosine_match(Embeddings(query), Embeddings(database), 1, "mls")  # type: ignore[arg-type]


@pytest.mark.parametrize("k", [1, 3, 7, 9])
def test_stable_topk_breaks_ties_by_the_lowest_index(k: int) -> None:
    from ualpr.evaluation.retrieval import stable_topk

    g = torch.Generator().manual_seed(0)
    scores = torch.randint(0, 3, (50, 7), generator=g).float()  # many ties
    index, values = stable_topk(scores, k)
    for row, (idx, val) in enumerate(zip(index.tolist(), values.tolist(), strict=True)):
        expected = sorted(range(7), key=lambda j: (-scores[row, j].item(), j))[:k]
        assert idx == expected and val == [scores[row, j].item() for j in expected]

"""Every matcher returns both uncertainties: its own and -(mean) top-1 cosine similarity."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from methods_toy import TinyNet, clouds

from ualpr.embeddings import Embeddings
from ualpr.methods.ensemble import Ensemble
from ualpr.methods.standard import Standard
from ualpr.methods.stun import STUN, STUNStudent


def _top1_cos(q: torch.Tensor, d: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    return (F.normalize(q, dim=-1) * F.normalize(d[:, idx], dim=-1)).sum(-1)  # (M, Nq)


def test_standard_uncertainty_is_minus_top1_cosine() -> None:
    method = Standard([TinyNet()])
    q, d = method.embed(clouds(4, seed=1)), method.embed(clouds(9, seed=2))
    m = method.match(q, d, k=3)
    cos = F.cosine_similarity(q.mean[0][:, None], d.mean[0][None], dim=-1)
    assert torch.equal(m.indices[:, 0], cos.argmax(1))
    assert torch.allclose(m.uncertainty, -cos.max(1).values, atol=1e-6)
    assert torch.allclose(m.similarity_uncertainty, m.uncertainty)


def test_ensemble_ranks_by_mean_cosine_and_offers_the_variance() -> None:
    members = [TinyNet(seed=s) for s in range(3)]
    q = Ensemble(members).embed(clouds(4, seed=1))
    d = Ensemble(members).embed(clouds(9, seed=2))
    m = Ensemble(members).match(q, d, k=2)
    v = Ensemble(members, uncertainty="variance").match(q, d, k=2)
    assert torch.equal(m.indices, v.indices)
    sims = _top1_cos(q.mean, d.mean, m.indices[:, 0])
    assert torch.allclose(m.uncertainty, -sims.mean(0), atol=1e-6)
    assert torch.allclose(v.uncertainty, sims.var(0, correction=0), atol=1e-6)
    assert torch.allclose(v.similarity_uncertainty, -sims.mean(0), atol=1e-6)


def test_stun_uncertainty_is_the_mean_query_variance() -> None:
    method = STUN([STUNStudent(TinyNet(), 16)])
    q, d = method.embed(clouds(4, seed=1)), method.embed(clouds(9, seed=2))
    assert q.variance is not None
    m = method.match(q, d, k=3)
    assert torch.allclose(m.uncertainty, q.variance[0].mean(1))
    sims = _top1_cos(q.mean, d.mean, m.indices[:, 0])
    assert torch.allclose(m.similarity_uncertainty, -sims[0], atol=1e-6)


def test_embeddings_from_any_method_feed_any_similarity_matcher() -> None:
    e = Embeddings(torch.randn(2, 5, 8))
    m = Ensemble([TinyNet(), TinyNet(seed=1)]).match(e, e, k=1)
    assert torch.equal(m.indices[:, 0], torch.arange(5))

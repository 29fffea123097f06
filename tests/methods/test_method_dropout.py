"""MC Dropout: only the dropout modules are stochastic, and only when asked."""

from __future__ import annotations

import pytest
import torch
from methods_toy import TinyNet, clouds

from ualpr.errors import ConfigError
from ualpr.methods.dropout import MCDropout
from ualpr.methods.embedding import embed_clouds, mc_dropout


def test_batch_norm_stays_in_eval_and_dropout_is_on_during_passes() -> None:
    net = TinyNet(p=0.5)
    net.train()  # whatever mode it came in, passes put BN in eval
    seen = {}

    def hook(module: torch.nn.Module, *_: object) -> None:
        seen[module] = module.training

    for m in (net.bn, net.dropout, net.lin):
        m.register_forward_hook(hook)
    before = net.bn.running_mean.clone()
    with mc_dropout([net], active=True):
        net(clouds(2))
    assert seen[net.dropout] is True
    assert seen[net.bn] is False and seen[net.lin] is False
    assert torch.equal(net.bn.running_mean, before)  # no statistics update
    assert net.training  # the mode is restored afterwards


def test_two_passes_differ_and_the_eval_network_is_deterministic() -> None:
    net = TinyNet(p=0.5)
    x = clouds(4)
    method = MCDropout([net], passes=2, seed=3)
    e = method.embed(x)
    assert e.mean.shape == (2, 4, 16)
    assert not torch.allclose(e.mean[0], e.mean[1])
    assert torch.equal(method.embed(x).mean, e.mean)  # same seed, same passes
    net.eval()
    with torch.no_grad():
        assert torch.equal(net(x), net(x))
    det = embed_clouds([net], x, passes=2, stochastic=False)
    assert torch.equal(det.mean[0], det.mean[1])


def test_dropout_needs_a_network_with_dropout() -> None:
    with pytest.raises(ConfigError, match="dropout"):
        MCDropout([TinyNet(p=0.0)])


def test_dropout_variance_uncertainty_is_the_spread_of_top1_similarity() -> None:
    net = TinyNet(p=0.5)
    q = MCDropout([net], passes=5, uncertainty="variance").embed(clouds(3, seed=1))
    d = MCDropout([net], passes=5).embed(clouds(8, seed=2))
    m = MCDropout([net], passes=5, uncertainty="variance").match(q, d, k=2)
    qn = torch.nn.functional.normalize(q.mean, dim=-1)
    dn = torch.nn.functional.normalize(d.mean, dim=-1)
    sims = (qn * dn[:, m.indices[:, 0]]).sum(-1)  # (M, Nq)
    assert torch.allclose(m.uncertainty, sims.var(0, correction=0), atol=1e-6)
    assert torch.allclose(m.similarity_uncertainty, -sims.mean(0), atol=1e-6)

"""The PPE and STUN losses and heads against direct computations."""

from __future__ import annotations

import math

import pytest
import torch
from methods_toy import TinyNet, clouds

from ualpr.methods.ppe import PPEHead, PPENetwork, mls_loss, mls_pairs
from ualpr.methods.stun import STUNStudent, stun_loss


def _mls_direct(mq, sq, mn, sn) -> float:
    total = 0.0
    for a, b, c, d in zip(mq.tolist(), sq.tolist(), mn.tolist(), sn.tolist()):
        total += (a - c) ** 2 / (b + d) + math.log(b + d)
    return -0.5 * total - 0.5 * len(mq) * math.log(2 * math.pi)


def test_mls_loss_is_mean_negative_mls_over_positive_pairs() -> None:
    g = torch.Generator().manual_seed(1)
    mu = torch.randn(5, 4, generator=g, dtype=torch.float64)
    var = torch.rand(5, 4, generator=g, dtype=torch.float64) + 0.1
    mask = torch.zeros(5, 5, dtype=torch.bool)
    pairs = [(0, 1), (1, 0), (2, 4), (4, 2), (3, 3)]  # the diagonal entry must be ignored
    for i, j in pairs:
        mask[i, j] = True
    expected = [-_mls_direct(mu[i], var[i], mu[j], var[j]) for i, j in pairs if i != j]
    got = mls_loss(mu, var, mask)
    assert abs(float(got) - sum(expected) / len(expected)) < 1e-10
    assert abs(float(mls_pairs(mu[0], var[0], mu[1], var[1])) - _mls_direct(
        mu[0], var[0], mu[1], var[1])) < 1e-10


def test_mls_has_the_difference_not_the_sum() -> None:
    mu = torch.tensor([[1.0, 2.0]])
    var = torch.full((1, 2), 0.5)
    same = mls_pairs(mu, var, mu, var)
    opposite = mls_pairs(mu, var, -mu, var)
    assert float(same) > float(opposite)  # identical descriptors are the most likely match


def test_mls_loss_without_pairs_is_zero_and_differentiable() -> None:
    mu = torch.randn(3, 4, requires_grad=True)
    loss = mls_loss(mu, torch.ones(3, 4), torch.eye(3, dtype=torch.bool))
    loss.backward()
    assert float(loss.detach()) == 0.0


def test_stun_loss_against_a_loop() -> None:
    g = torch.Generator().manual_seed(2)
    t = torch.randn(3, 6, generator=g, dtype=torch.float64)
    s = torch.randn(3, 6, generator=g, dtype=torch.float64)
    var = torch.rand(3, 6, generator=g, dtype=torch.float64) * 0.9 + 0.05
    per_cloud = []
    for b in range(3):
        total = 0.0
        for d in range(6):
            v = float(var[b, d])
            total += (float(t[b, d]) - float(s[b, d])) ** 2 / (2 * v + 1e-6) + 0.5 * math.log(v)
        per_cloud.append(total)
    assert abs(float(stun_loss(t, s, var)) - sum(per_cloud) / 3) < 1e-10


def test_ppe_head_starts_small_and_has_standard_batch_norm() -> None:
    head = PPEHead(dim=16, hidden=8).eval()
    var = head(torch.randn(4, 16))
    assert torch.allclose(var, torch.full_like(var, 1e-6 + math.exp(-7)), rtol=1e-3)
    bn = head.mlp[1]
    assert isinstance(bn, torch.nn.BatchNorm1d)
    assert bn.eps == 1e-5 and bn.momentum == 0.1  # not the released code's swapped values
    assert abs(float(head.scale.detach()) - 1e-4) < 1e-9 and float(head.shift.detach()) == -7.0


def test_ppe_backbone_is_frozen_and_head_is_on_the_descriptor() -> None:
    net = PPENetwork(TinyNet(), PPEHead(16, 8))
    net.train()
    assert not net.net.training and not net.net.bn.training
    assert not any(p.requires_grad for p in net.net.parameters())
    x = clouds(3)
    mu, var = net(x)
    assert mu.shape == var.shape == (3, 16)
    assert torch.allclose(mu.norm(dim=1), torch.ones(3))
    net.eval()
    assert torch.allclose(net.forward_prepared(net.prepare(x))[1], net(x)[1])


def test_stun_student_outputs_descriptor_and_sigmoid_variance() -> None:
    base = TinyNet().eval()
    student = STUNStudent(base, 16).eval()
    x = clouds(2)
    mu, var = student(x)
    assert torch.equal(mu, base(x))
    assert bool(((var > 0) & (var < 1)).all())


def test_stun_unit_head_ignores_the_descriptor_norm() -> None:
    head = STUNStudent(TinyNet(), 16, normalized_head=True).head
    raw = STUNStudent(TinyNet(), 16)
    raw.head = head
    unit = STUNStudent(TinyNet(), 16, normalized_head=True)
    unit.head = head
    d = torch.rand(4, 16) + 0.1  # non-negative, like GeM
    assert torch.allclose(unit.from_descriptor(d)[1], unit.from_descriptor(3 * d)[1])
    assert not torch.allclose(raw.from_descriptor(d)[1], raw.from_descriptor(3 * d)[1])


def test_stun_options_are_checked() -> None:
    from ualpr.errors import ConfigError
    from ualpr.methods.base import parse_options
    from ualpr.methods.stun import STUNTrainOptions

    assert parse_options(STUNTrainOptions, {"init": "scratch"}, "t").init == "scratch"
    with pytest.raises(ConfigError, match="init"):
        parse_options(STUNTrainOptions, {"init": "random"}, "t")

"""PointNetVLAD / NetVLAD: shapes, the VLAD formula against a direct loop, invariances, dropout."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from ualpr.errors import ConfigError
from ualpr.models import build_model
from ualpr.models.netvlad import NetVLAD
from ualpr.models.pointnetvlad import PointNetVLAD

TINY = dict(feature_size=32, clusters=4, output_dim=16)


def test_default_descriptor_is_256_d_from_64_clusters() -> None:
    model = PointNetVLAD()
    assert model.netvlad.cluster_size == 64 and model.output_dim == 256
    assert model.netvlad.hidden1_weights.shape == (64 * 1024, 256)


def test_registry_builds_it_and_forward_gives_b_by_d() -> None:
    model = build_model("pointnetvlad", **TINY).eval()
    out = model(torch.rand(3, 100, 3) * 2 - 1)
    assert out.shape == (3, 16) and torch.isfinite(out).all()
    with pytest.raises(ConfigError, match="pointnetvlad"):
        build_model("pointnetvlad", bogus=1)


def test_netvlad_matches_direct_residual_sum() -> None:
    torch.manual_seed(0)
    vlad = NetVLAD(feature_size=5, cluster_size=3, output_dim=4, gating=False,
                   add_batch_norm=False).eval()
    x = torch.randn(2, 7, 5)
    got = vlad(x)
    want = []
    for b in range(2):
        logits = x[b] @ vlad.cluster_weights + vlad.cluster_biases
        assign = torch.softmax(logits, dim=1)  # (N, K)
        cols = []
        for k in range(3):
            centre = vlad.cluster_weights2[0, :, k]
            cols.append(sum(assign[i, k] * (x[b, i] - centre) for i in range(7)))
        v = F.normalize(torch.stack(cols, dim=1), dim=0).flatten()  # (D, K) row-major as model
        v = F.normalize(v, dim=0) @ vlad.hidden1_weights
        want.append(v)
    want = vlad.bn2(torch.stack(want))
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)


def test_descriptor_ignores_point_order() -> None:
    torch.manual_seed(1)
    model = PointNetVLAD(**TINY).eval()
    clouds = torch.rand(2, 64, 3)
    perm = torch.randperm(64)
    torch.testing.assert_close(model(clouds), model(clouds[:, perm]), rtol=1e-4, atol=1e-5)


def test_transform_nets_start_as_identity_and_are_optional() -> None:
    model = PointNetVLAD(**TINY).eval()
    t = model.input_tnet(torch.rand(2, 3, 50))
    torch.testing.assert_close(t, torch.eye(3).expand(2, 3, 3))
    bare = PointNetVLAD(**TINY, input_transform=False, feature_transform=False)
    assert bare.input_tnet is None and bare.feature_tnet is None
    assert sum(p.numel() for p in bare.parameters()) < sum(p.numel() for p in model.parameters())


def test_dropout_is_stochastic_in_train_mode_only() -> None:
    torch.manual_seed(2)
    model = PointNetVLAD(**TINY, dropout=0.5)
    clouds = torch.rand(4, 64, 3)
    model.eval()
    torch.testing.assert_close(model(clouds), model(clouds))
    model.train()
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm1d):
            m.eval()  # keep batch statistics out of the comparison: only dropout varies
    assert not torch.allclose(model(clouds), model(clouds))
    assert isinstance(model.dropout, torch.nn.Dropout) and model.dropout.p == 0.5
    with pytest.raises(ValueError):
        PointNetVLAD(**TINY, dropout=1.0)


def test_gradients_reach_every_parameter() -> None:
    model = PointNetVLAD(**TINY)
    model(torch.rand(4, 32, 3)).pow(2).sum().backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None]
    assert not missing

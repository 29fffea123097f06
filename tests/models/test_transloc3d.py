"""TransLoc3D: each part on its own (dilated conv, SK attention, segment softmax, external
attention, sparse NetVLAD) and the whole network (shapes, invariances, gradients, preparation)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import torch.nn.functional as F  # noqa: N812
from plane_clouds import plane_clouds
from torch import nn

from ualpr.models import build_model
from ualpr.models.netvlad import NetVLAD
from ualpr.models.transloc3d import (
    AdaptiveReceptiveField,
    DilatedSparseConv3d,
    ExternalAttention,
    ExternalTransformer,
    SparseNetVLAD,
    TransLoc3D,
    pad_segments,
    segment_softmax,
)
from ualpr.sparse import SparseTensor
from ualpr.training.config import load_config

TINY = dict(quantization_step=0.05, planes=(8, 16), channels=16, heads=2, memory_units=8,
            clusters=4, output_dim=16)
CONFIGS = Path(__file__).resolve().parents[2] / "configs" / "train"


def clouds(b: int = 2, n: int = 300, seed: int = 0, dtype=torch.float64) -> torch.Tensor:
    return plane_clouds(b, n, seed, dtype)


def model(**kw) -> TransLoc3D:
    torch.manual_seed(0)
    net = TransLoc3D(**{**TINY, **kw}).double()
    # non-trivial running statistics, so eval mode is really different from train mode
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, nn.BatchNorm1d):
                m.running_mean.normal_(0, 0.1)
                m.running_var.uniform_(0.5, 1.5)
    return net.eval()


def random_sparse(n_per_cloud: list[int], channels: int, seed: int = 0,
                  extent: int = 6) -> SparseTensor:
    """Distinct random voxels per cloud in a small cube, random float64 features."""
    g = torch.Generator().manual_seed(seed)
    rows = []
    for b, n in enumerate(n_per_cloud):
        cells = torch.randperm(extent ** 3, generator=g)[:n]
        xyz = torch.stack([cells // extent ** 2, cells // extent % extent, cells % extent], 1)
        rows.append(torch.cat([torch.full((n, 1), b), xyz - extent // 2], 1))
    coords = torch.cat(rows)
    feats = torch.randn(len(coords), channels, generator=g, dtype=torch.float64)
    return SparseTensor.from_coords(coords, feats)


# --------------------------------------------------------------------------- the parts
def test_segment_softmax_equals_a_per_cloud_loop() -> None:
    g = torch.Generator().manual_seed(1)
    segments = torch.randint(0, 4, (50,), generator=g)
    segments[:4] = torch.arange(4)  # every segment present
    logits = torch.randn(50, 3, 5, generator=g, dtype=torch.float64) * 10
    got = segment_softmax(logits, segments, 4)
    want = torch.empty_like(logits)
    for s in range(4):
        rows = segments == s
        want[rows] = torch.softmax(logits[rows], dim=0)
    torch.testing.assert_close(got, want)
    sums = torch.zeros(4, 3, 5, dtype=torch.float64).index_add(0, segments, got)
    torch.testing.assert_close(sums, torch.ones_like(sums))


def test_pad_segments_groups_rows_per_segment_in_order() -> None:
    segments = torch.tensor([1, 0, 1, 2, 0, 1])
    feats = torch.arange(6.0)[:, None]
    padded, mask = pad_segments(feats, segments, 4)
    assert padded.shape == (4, 3, 1)
    assert padded[0, :2, 0].tolist() == [1.0, 4.0] and padded[1, :, 0].tolist() == [0.0, 2.0, 5.0]
    assert mask.sum(1).tolist() == [2, 3, 1, 0] and padded[~mask].abs().sum() == 0


@pytest.mark.parametrize("dilation", [1, 2, 3])
def test_dilated_conv_equals_dense_dilated_conv3d(dilation: int) -> None:
    x = random_sparse([40, 25], 3, seed=dilation)
    torch.manual_seed(dilation)
    conv = DilatedSparseConv3d(3, 4, 3, dilation, bias=True).double()
    out = conv(x)
    extent = 6
    dense = torch.zeros(2, 3, extent, extent, extent, dtype=torch.float64)
    c = x.coords
    dense[c[:, 0], :, c[:, 1] + 3, c[:, 2] + 3, c[:, 3] + 3] = x.feats
    w = conv.weight.permute(2, 1, 0).reshape(4, 3, 3, 3, 3)  # (K, in, out) -> (out, in, kx, ky, kz)
    ref = F.conv3d(dense, w, conv.bias, padding=dilation, dilation=dilation)
    want = ref[c[:, 0], :, c[:, 1] + 3, c[:, 2] + 3, c[:, 3] + 3]
    torch.testing.assert_close(out.feats, want)


def test_sk_channel_attention_weights_sum_to_one_over_branches() -> None:
    torch.manual_seed(0)
    arf = AdaptiveReceptiveField(5, 8, branches=((3, 1), (3, 2), (3, 3))).double().eval()
    weights = arf.branch_weights(torch.randn(4, 8, dtype=torch.float64))
    assert weights.shape == (4, 3, 8) and (weights > 0).all()
    torch.testing.assert_close(weights.sum(1), torch.ones(4, 8, dtype=torch.float64))
    x = random_sparse([30, 20], 5)
    seen = []
    orig = arf.branch_weights
    arf.branch_weights = lambda pooled: seen.append(orig(pooled)) or seen[-1]  # type: ignore
    out = arf(x)
    assert out.feats.shape == (50, 8) and len(seen) == 1 and seen[0].shape == (2, 3, 8)
    torch.testing.assert_close(seen[0].sum(1), torch.ones(2, 8, dtype=torch.float64))


def test_external_attention_is_doubly_normalised_per_cloud() -> None:
    torch.manual_seed(0)
    ea = ExternalAttention(8, heads=2, memory_units=5).double()
    x = random_sparse([12, 7, 9], 8)
    seg = x.batch_index()
    attn = ea.attention(x.feats, seg, 3)  # (N, heads, memory)
    assert attn.shape == (28, 2, 5)
    torch.testing.assert_close(attn.sum(-1), torch.ones(28, 2, dtype=torch.float64))
    # the L1 step rescales rows only: before it, every (cloud, head, unit) column summed to 1,
    # so the attention of one cloud is unchanged if the other clouds are removed
    for b in range(3):
        rows = seg == b
        alone = ea.attention(x.feats[rows], torch.zeros(int(rows.sum()), dtype=torch.long), 1)
        torch.testing.assert_close(attn[rows], alone)


def test_transformer_is_equivariant_and_netvlad_invariant_to_voxel_order() -> None:
    torch.manual_seed(0)
    transformer = ExternalTransformer(8, layers=2, heads=2, memory_units=5).double().eval()
    vlad = SparseNetVLAD(8, 4, 6).double().eval()
    x = random_sparse([15, 11], 8)
    perm = torch.randperm(len(x))
    feats, seg = x.feats[perm], x.batch_index()[perm]
    out = x.feats
    out_p = feats
    for layer in transformer.layers:
        out, out_p = layer(out, x.batch_index(), 2), layer(out_p, seg, 2)
    torch.testing.assert_close(out_p, out[perm])
    torch.testing.assert_close(vlad.forward_segments(out_p, seg, 2),
                               vlad.forward_segments(out, x.batch_index(), 2))


def test_sparse_netvlad_equals_dense_netvlad_on_equal_sized_clouds() -> None:
    torch.manual_seed(0)
    vlad = SparseNetVLAD(8, 4, 6).double().eval()
    dense = NetVLAD(8, 4, 6).double().eval()
    dense.load_state_dict(vlad.state_dict())
    x = random_sparse([10, 10], 8)
    torch.testing.assert_close(vlad(x), dense(x.feats.view(2, 10, 8)))


# --------------------------------------------------------------------------- the network
def test_forward_shape_registry_and_defaults() -> None:
    net = build_model("transloc3d", **TINY)
    assert isinstance(net, TransLoc3D)
    with torch.no_grad():
        d = net.eval()(clouds(3, dtype=torch.float32))
    assert d.shape == (3, 16) and torch.isfinite(d).all()
    assert not torch.allclose(d[0], d[1])
    default = TransLoc3D()
    assert default.output_dim == 256 and default.quantization_step == 0.01
    assert default.dropout.p == 0.0


def test_shuffling_points_within_each_cloud_keeps_the_descriptor() -> None:
    net = model()
    c = clouds(2)
    g = torch.Generator().manual_seed(3)
    shuffled = torch.stack([ci[torch.randperm(ci.shape[0], generator=g)] for ci in c])
    with torch.no_grad():
        torch.testing.assert_close(net(shuffled), net(c), atol=1e-5, rtol=0)


def test_a_clouds_descriptor_does_not_depend_on_the_rest_of_the_batch() -> None:
    net = model()
    c = clouds(3, seed=1)
    small = clouds(1, n=60, seed=2).repeat(1, 5, 1)  # fewer voxels: other padding in NetVLAD
    with torch.no_grad():
        alone = net(c[:1])
        batch = net(torch.cat([c, small]))
        torch.testing.assert_close(batch[:1], alone, atol=1e-10, rtol=0)
        torch.testing.assert_close(net(c)[1:2], net(c[1:2]), atol=1e-10, rtol=0)


def test_gradients_reach_every_parameter() -> None:
    torch.manual_seed(0)
    net = TransLoc3D(**TINY).double().train()
    out = net(clouds(3))
    proj = torch.randn(out.shape, generator=torch.Generator().manual_seed(0), dtype=out.dtype)
    (out * proj).sum().backward()
    for name, p in net.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
        assert p.grad.abs().max() > 0, name


def test_prepare_and_forward_prepared_equal_forward_and_share_maps() -> None:
    a, b = model(), model()
    with torch.no_grad():
        for p in b.parameters():
            p.mul_(0.9)
    c = clouds(2)
    x = a.prepare(c)
    n_maps = len(x.cache)
    assert n_maps > 0
    with torch.no_grad():
        torch.testing.assert_close(a.forward_prepared(x), a(c))
        torch.testing.assert_close(b.forward_prepared(x), b(c))
    assert len(x.cache) == n_maps  # prepare built every map the two passes needed


def test_dropout_slot_is_the_only_stochastic_part() -> None:
    net = model(dropout=0.5)
    drops = [m for m in net.modules() if isinstance(m, nn.Dropout)]
    assert drops == [net.dropout] and net.dropout.p == 0.5
    c = clouds(2)
    with torch.no_grad():
        torch.testing.assert_close(net(c), net(c))  # eval: deterministic
        net.dropout.train()
        assert not torch.allclose(net(c), net(c))


def test_training_configs_build_and_carry_the_paper_settings() -> None:
    paper = load_config(CONFIGS / "transloc3d.yaml")
    t = paper.train
    assert (t.batch_size, t.batch_size_limit, t.lr, t.epochs) == (32, 64, 2e-4, 80)
    assert paper.model.name == "transloc3d"
    smoke = load_config(CONFIGS / "transloc3d_smoke.yaml")
    net = build_model(smoke.model.name, **smoke.model.kwargs).eval()
    with torch.no_grad():
        assert net(clouds(2, dtype=torch.float32)).shape == (2, net.output_dim)

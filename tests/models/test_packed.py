"""Packed MinkLoc3D: M members of 1/M the width inside one network, exactly M narrow networks."""

from __future__ import annotations

import pytest
import torch

from ualpr.models.minkloc3d import MinkLoc3D
from ualpr.models.packed import BlockDiagonal, group_of, member_state_dict
from ualpr.sparse.nn import SparseConv3d, SparseConvTranspose3d

KW = dict(quantization_step=0.05, planes=(8, 16, 16), output_dim=16)


def _clouds(n: int = 3, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 300, 3, generator=g) * 2 - 1


def _narrow(groups: int) -> MinkLoc3D:
    return MinkLoc3D(quantization_step=0.05, planes=tuple(p // groups for p in KW["planes"]),
                     output_dim=KW["output_dim"] // groups)


@pytest.mark.parametrize("groups", [2, 4])
@pytest.mark.parametrize("train", [False, True])
def test_each_member_is_the_narrow_network_with_its_weights(groups: int, train: bool) -> None:
    torch.manual_seed(0)
    packed = MinkLoc3D(**KW, groups=groups)
    with torch.no_grad():  # non-trivial batch-norm statistics and affine parameters
        for m in packed.modules():
            if isinstance(m, torch.nn.BatchNorm1d):
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.2, 0.2)
                m.running_mean.uniform_(-0.1, 0.1)
                m.running_var.uniform_(0.5, 1.5)
    packed.train(train)
    x = _clouds()
    out = packed(x)
    width = KW["output_dim"] // groups
    for g in range(groups):
        narrow = _narrow(groups)
        narrow.load_state_dict(member_state_dict(packed, g, groups), strict=True)
        narrow.train(train)
        assert torch.allclose(narrow(x), out[:, g * width:(g + 1) * width], atol=1e-5), g


def test_gradients_never_cross_groups_and_training_keeps_blocks() -> None:
    torch.manual_seed(1)
    packed = MinkLoc3D(**KW, groups=2).train()
    opt = torch.optim.Adam(packed.parameters(), lr=1e-2, weight_decay=1e-3)
    for seed in range(2):
        loss = packed(_clouds(seed=seed))[:, :8].pow(2).sum()  # only member 0's output
        opt.zero_grad()
        loss.backward()
        opt.step()
    for m in packed.modules():
        if isinstance(m, (SparseConv3d, SparseConvTranspose3d)):
            grad = m.parametrizations.weight.original.grad
            mask = BlockDiagonal(m.in_channels, m.out_channels, 2).mask.bool().expand_as(grad)
            assert torch.count_nonzero(grad[~mask]) == 0
            # member 1 got no gradient from a loss on member 0 (shared input channel aside)
            rows = group_of(m.in_channels, 2)
            member1 = grad[:, (rows == 1) | (rows < 0)][:, :, group_of(m.out_channels, 2) == 1]
            assert torch.count_nonzero(member1) == 0
            w = m.weight
            assert torch.count_nonzero(w[~mask.expand_as(w)]) == 0


def test_members_start_as_freshly_initialised_narrow_networks() -> None:
    """In-block weights are scaled so each member's initial weights have a narrow network's
    spread (Kaiming fan-out over the member's own channels)."""
    torch.manual_seed(0)
    packed = MinkLoc3D(quantization_step=0.05, planes=(32, 64, 64), output_dim=64, groups=4)
    narrow = MinkLoc3D(quantization_step=0.05, planes=(8, 16, 16), output_dim=16)
    a = member_state_dict(packed, 0, 4)["backbone.blocks.1.0.conv1.weight"]
    b = narrow.state_dict()["backbone.blocks.1.0.conv1.weight"]
    assert a.shape == b.shape
    assert a.std().item() == pytest.approx(b.std().item(), rel=0.15)


def test_bad_groupings_are_refused() -> None:
    with pytest.raises(ValueError, match="do not split"):
        MinkLoc3D(**KW, groups=3)
    with pytest.raises(ValueError, match="ECA"):
        MinkLoc3D(**KW, groups=2, block="eca")
    assert group_of(1, 4).tolist() == [-1]
    assert group_of(8, 4).tolist() == [0, 0, 1, 1, 2, 2, 3, 3]


def test_one_group_is_the_plain_network() -> None:
    torch.manual_seed(3)
    a = MinkLoc3D(**KW)
    torch.manual_seed(3)
    b = MinkLoc3D(**KW, groups=1)
    assert a.state_dict().keys() == b.state_dict().keys()
    x = _clouds()
    assert torch.equal(a.eval()(x), b.eval()(x))

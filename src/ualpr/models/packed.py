"""Packed ensembles: M independent narrow networks inside the layers of one network.

After Laurent et al., "Packed-Ensembles for Efficient Uncertainty Estimation" (ICLR 2023). Every
convolution's weight is block-diagonal over M channel groups, so group g's channels only ever
see group g's channels: the network is M networks of 1/M the width that share one
quantisation, one set of kernel maps and one call per layer. Batch norm and ReLU act per
channel and keep the groups apart; the descriptor (B, M * L) is the M member descriptors side
by side. A first layer with one input channel (MinkLoc3D's constant voxel feature) gives every
group the same input. Nothing else is shared but GeM's exponent p, one learnable scalar.

The masks are `torch.nn.utils.parametrize` parametrizations, so weights outside the blocks are
zero in the forward pass whatever the optimiser does to the stored ones, and gradients never
reach them. `member_state_dict` cuts member g out as a plain narrow network's weights.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn
from torch.nn.utils import parametrize

from ualpr.sparse.nn import SparseConv3d, SparseConvTranspose3d

_CONVS = (SparseConv3d, SparseConvTranspose3d)


def group_of(channels: int, groups: int) -> Tensor:
    """The group of each of `channels` channels (contiguous blocks); one channel is shared."""
    if channels == 1:
        return torch.full((1,), -1)
    if channels % groups:
        raise ValueError(f"{channels} channels do not split into {groups} groups")
    return torch.arange(channels) // (channels // groups)


class BlockDiagonal(nn.Module):
    """weight (K, C_in, C_out) -> weight * mask, mask[:, i, o] = group(i) == group(o)."""

    def __init__(self, in_channels: int, out_channels: int, groups: int) -> None:
        super().__init__()
        gi, go = group_of(in_channels, groups), group_of(out_channels, groups)
        mask = (gi[:, None] == go[None, :]) | (gi[:, None] < 0)
        self.register_buffer("mask", mask.to(torch.float32)[None], persistent=False)

    def forward(self, weight: Tensor) -> Tensor:
        return weight * self.mask.to(weight.dtype)


def pack(module: nn.Module, groups: int) -> nn.Module:
    """Make every sparse convolution in `module` block-diagonal over `groups` channel groups.

    Weights are scaled by sqrt(groups) first: their initialisations scale as 1 / sqrt(fan),
    and a member's fan is 1/groups of the packed layer's, so each member starts as a freshly
    initialised narrow network would.
    """
    if groups < 1:
        raise ValueError(f"groups must be >= 1, got {groups}")
    if groups == 1:
        return module
    for m in list(module.modules()):
        if isinstance(m, _CONVS):
            with torch.no_grad():
                m.weight.mul_(math.sqrt(groups))
            parametrize.register_parametrization(
                m, "weight", BlockDiagonal(m.in_channels, m.out_channels, groups))
    return module


def member_state_dict(module: nn.Module, member: int, groups: int) -> dict[str, Tensor]:
    """Member `member`'s weights as those of the same network built `groups` times narrower
    (planes and output_dim divided by `groups`): convolution blocks and channel slices."""
    out: dict[str, Tensor] = {}
    for name, m in module.named_modules():
        prefix = f"{name}." if name else ""
        if isinstance(m, _CONVS):
            gi, go = group_of(m.in_channels, groups), group_of(m.out_channels, groups)
            rows = (gi == member) | (gi < 0)
            w = m.weight.detach()  # the masked weight
            out[prefix + "weight"] = w[:, rows][:, :, go == member].clone()
            if m.bias is not None:
                out[prefix + "bias"] = m.bias.detach()[go == member].clone()
        elif isinstance(m, nn.modules.batchnorm._BatchNorm):
            keep = group_of(m.num_features, groups) == member
            for key, value in m.state_dict().items():
                out[prefix + key] = (value[keep] if value.ndim == 1 else value).clone()
        elif not any(True for _ in m.children()):
            for key, value in m.state_dict().items():
                out[prefix + key] = value.detach().clone()
    return out

"""Layers shared by the networks: GeM pooling and efficient channel attention (ECA)."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from ualpr.sparse import SparseTensor, gem_pool, global_avg_pool


class GeM(nn.Module):
    """Generalised-mean pooling per cloud with a learnable exponent ``p`` (MinkLoc3D: init 3).

    p = 1 is average pooling, large p approaches max pooling; learning p lets the network choose.
    The parameter is named ``p`` as in MinkLoc3D's checkpoints (``pooling.p``).
    """

    def __init__(self, p: float = 3.0, eps: float = 1e-6) -> None:
        super().__init__()
        self.p = nn.Parameter(torch.ones(1) * p)
        self.eps = eps

    def forward(self, x: SparseTensor) -> Tensor:
        return gem_pool(x, self.p, self.eps)

    def extra_repr(self) -> str:
        return f"p={float(self.p.detach()[0]):.4f}, eps={self.eps}"


def eca_kernel_size(channels: int, gamma: int = 2, b: int = 1) -> int:
    """ECA-Net's adaptive 1-D kernel size: the odd number nearest |log2(C) + b| / gamma."""
    t = int(abs((math.log2(channels) + b) / gamma))
    return t if t % 2 else t + 1


class ECA(nn.Module):
    """Efficient channel attention (MinkLoc3Dv2): a per-cloud channel gate from a 1-D conv over
    the average-pooled channels; cheap, and it lets each cloud re-weight its features."""

    def __init__(self, channels: int, gamma: int = 2, b: int = 1) -> None:
        super().__init__()
        k = eca_kernel_size(channels, gamma, b)
        self.conv = nn.Conv1d(1, 1, kernel_size=k, padding=(k - 1) // 2, bias=False)

    def forward(self, x: SparseTensor) -> SparseTensor:
        y = global_avg_pool(x)  # (B, C)
        gate = torch.sigmoid(self.conv(y[:, None, :])[:, 0, :])
        return x.replace(x.feats * gate.index_select(0, x.batch_index()))

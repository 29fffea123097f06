"""A tiny stand-in network that follows the model contract, including prepare/forward_prepared.

It has what matters for the method tests and nothing more: a quantisation step (the shareable
preparation), batch norm (must stay in eval mode under MC Dropout) and one dropout module.
"""

from __future__ import annotations

import torch
from torch import nn


class Prepared:
    def __init__(self, voxels: torch.Tensor) -> None:
        self.voxels = voxels


class TinyNet(nn.Module):
    def __init__(self, dim: int = 16, quantization_step: float = 0.05, p: float = 0.0,
                 seed: int = 0) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.quantization_step = quantization_step
        self.lin = nn.Linear(3, 32)
        self.bn = nn.BatchNorm1d(32)
        self.lateral = nn.Linear(32, 32)
        self.dropout = nn.Dropout(p)
        self.out = nn.Linear(32, dim)
        with torch.no_grad():
            for param in self.parameters():
                param.copy_(torch.randn(param.shape, generator=g) * 0.5)
            self.bn.running_mean.normal_(0, 0.1, generator=g)
            self.bn.running_var.uniform_(0.5, 1.5, generator=g)
        self.prepare_calls = 0
        self.forward_calls = 0

    def prepare(self, clouds: torch.Tensor) -> Prepared:
        self.prepare_calls += 1
        return Prepared(torch.round(clouds / self.quantization_step) * self.quantization_step)

    def forward_prepared(self, x: Prepared) -> torch.Tensor:
        self.forward_calls += 1
        b, p, _ = x.voxels.shape
        h = self.lin(x.voxels).reshape(b * p, -1)
        h = torch.relu(self.bn(h)).reshape(b, p, -1)
        h = self.dropout(self.lateral(h))
        return self.out(h.max(dim=1).values)

    def forward(self, clouds: torch.Tensor) -> torch.Tensor:
        return self.forward_prepared(self.prepare(clouds))


def clouds(n: int = 6, points: int = 64, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, points, 3, generator=g) * 2 - 1

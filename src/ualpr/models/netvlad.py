"""NetVLAD aggregation with context gating, as PointNetVLAD's `NetVLADLoupe`.

Local features (B, N, D) are softly assigned to K learned clusters; the residuals to the cluster
centres are summed per cluster, intra- and globally L2-normalised, projected to the output size
and re-weighted by a context gate. Follows the PyTorch port of PointNetVLAD layer for layer
(batch-normalised assignment, 1/sqrt(D) initialisation) so trained behaviour is comparable.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


class GatingContext(nn.Module):
    """Context gating: `x * sigmoid(BN(x W))`, so the descriptor can damp its own dimensions."""

    def __init__(self, dim: int, add_batch_norm: bool = True) -> None:
        super().__init__()
        self.gating_weights = nn.Parameter(torch.randn(dim, dim) / math.sqrt(dim))
        self.add_batch_norm = add_batch_norm
        if add_batch_norm:
            self.bn = nn.BatchNorm1d(dim)
        else:
            self.gating_biases = nn.Parameter(torch.randn(dim) / math.sqrt(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        gates = x @ self.gating_weights
        gates = self.bn(gates) if self.add_batch_norm else gates + self.gating_biases
        return x * torch.sigmoid(gates)


class NetVLAD(nn.Module):
    """NetVLAD over (B, N, feature_size) local features -> (B, output_dim) descriptor."""

    def __init__(
        self,
        feature_size: int = 1024,
        cluster_size: int = 64,
        output_dim: int = 256,
        gating: bool = True,
        add_batch_norm: bool = True,
    ) -> None:
        super().__init__()
        self.feature_size = feature_size
        self.cluster_size = cluster_size
        self.output_dim = output_dim
        self.add_batch_norm = add_batch_norm
        scale = 1.0 / math.sqrt(feature_size)
        self.cluster_weights = nn.Parameter(torch.randn(feature_size, cluster_size) * scale)
        self.cluster_weights2 = nn.Parameter(torch.randn(1, feature_size, cluster_size) * scale)
        self.hidden1_weights = nn.Parameter(
            torch.randn(cluster_size * feature_size, output_dim) * scale
        )
        if add_batch_norm:
            self.bn1 = nn.BatchNorm1d(cluster_size)
        else:
            self.cluster_biases = nn.Parameter(torch.randn(cluster_size) * scale)
        self.bn2 = nn.BatchNorm1d(output_dim)
        self.gating = GatingContext(output_dim, add_batch_norm) if gating else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        if d != self.feature_size:
            raise ValueError(f"NetVLAD expects {self.feature_size}-d features, got {d}")
        activation = x @ self.cluster_weights  # (B, N, K)
        if self.add_batch_norm:
            activation = self.bn1(activation.reshape(-1, self.cluster_size)).reshape(b, n, -1)
        else:
            activation = activation + self.cluster_biases
        activation = torch.softmax(activation, dim=-1)
        a = activation.sum(dim=-2, keepdim=True) * self.cluster_weights2  # (B, D, K)
        vlad = (activation.transpose(1, 2) @ x).transpose(1, 2) - a  # (B, D, K)
        vlad = F.normalize(vlad, p=2, dim=1)  # intra-normalisation
        vlad = F.normalize(vlad.reshape(b, -1), p=2, dim=1)
        vlad = self.bn2(vlad @ self.hidden1_weights)
        if self.gating is not None:
            vlad = self.gating(vlad)
        return vlad

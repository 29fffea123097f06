"""PointNetVLAD (Uy & Lee, 2018) in plain PyTorch: PointNet local features + NetVLAD -> 256-d.

The PointNet trunk is the original's: an optional input transform net (3x3 T-Net), shared MLPs
64-64, an optional feature transform net (64x64 T-Net), shared MLPs 64-128-1024, each followed by
batch norm and ReLU. NetVLAD (64 clusters, context gating) aggregates the 1024-d point features.

MC Dropout: `dropout` > 0 adds element-wise dropout on the per-point features just before the
NetVLAD aggregation, the same place MinkLoc3D drops features before GeM pooling, so both
networks expose their stochastic pass at the local-feature -> global-descriptor boundary.
"""

from __future__ import annotations

import torch
from torch import nn

from ualpr.models.netvlad import NetVLAD


def _shared_mlp(channels: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for c_in, c_out in zip(channels[:-1], channels[1:]):
        layers += [nn.Conv1d(c_in, c_out, 1), nn.BatchNorm1d(c_out), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


class TNet(nn.Module):
    """Predicts a k x k transform from the cloud itself; starts as the identity."""

    def __init__(self, k: int, width: int = 1024) -> None:
        super().__init__()
        self.k = k
        self.features = _shared_mlp([k, 64, 128, width])
        self.head = nn.Sequential(
            nn.Linear(width, 512), nn.BatchNorm1d(512), nn.ReLU(inplace=True),
            nn.Linear(512, 256), nn.BatchNorm1d(256), nn.ReLU(inplace=True),
            nn.Linear(256, k * k),
        )
        nn.init.zeros_(self.head[-1].weight)
        nn.init.zeros_(self.head[-1].bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # x: (B, k, N)
        f = self.features(x).amax(dim=2)
        eye = torch.eye(self.k, device=x.device, dtype=x.dtype).flatten()
        return (self.head(f) + eye).reshape(-1, self.k, self.k)


class PointNetVLAD(nn.Module):
    """`forward(clouds (B, N, 3)) -> (B, output_dim)` place descriptors."""

    def __init__(
        self,
        feature_size: int = 1024,
        clusters: int = 64,
        output_dim: int = 256,
        input_transform: bool = True,
        feature_transform: bool = True,
        gating: bool = True,
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        if not 0.0 <= dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {dropout}")
        self.output_dim = output_dim
        # The T-Nets are 1024 wide in the original; tiny test models shrink them with the trunk.
        width = min(1024, max(64, feature_size))
        self.input_tnet = TNet(3, width) if input_transform else None
        self.mlp1 = _shared_mlp([3, 64, 64])
        self.feature_tnet = TNet(64, width) if feature_transform else None
        self.mlp2 = _shared_mlp([64, 64, 128, feature_size])
        self.dropout = nn.Dropout(dropout) if dropout > 0 else nn.Identity()
        self.netvlad = NetVLAD(feature_size, clusters, output_dim, gating=gating)

    def local_features(self, clouds: torch.Tensor) -> torch.Tensor:
        """Per-point features (B, N, feature_size), before dropout and aggregation."""
        if clouds.ndim != 3 or clouds.shape[-1] != 3:
            raise ValueError(f"expected clouds of shape (B, N, 3), got {tuple(clouds.shape)}")
        x = clouds.transpose(1, 2)  # (B, 3, N)
        if self.input_tnet is not None:
            x = torch.bmm(self.input_tnet(x).transpose(1, 2), x)
        x = self.mlp1(x)
        if self.feature_tnet is not None:
            x = torch.bmm(self.feature_tnet(x).transpose(1, 2), x)
        return self.mlp2(x).transpose(1, 2)

    def forward(self, clouds: torch.Tensor) -> torch.Tensor:
        return self.netvlad(self.dropout(self.local_features(clouds)))

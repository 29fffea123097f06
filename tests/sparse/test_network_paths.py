"""Fast paths the sparse backend's speed work added to MinkLoc3D: same values and gradients."""

from __future__ import annotations

import torch

from ualpr.models.minkloc3d import MinkLoc3D


def _clouds(b: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    return (torch.rand(b, 600, 3, generator=g, dtype=torch.float64) * 2 - 1) * 0.3


def test_fused_top_down_gradients_equal_unfused() -> None:
    torch.manual_seed(0)
    fused = MinkLoc3D(planes=(8, 16, 16), output_dim=32).double().train()
    plain = MinkLoc3D(planes=(8, 16, 16), output_dim=32, fuse_top_down=False).double().train()
    plain.load_state_dict(fused.state_dict())
    c = _clouds(2)
    r = torch.randn(2, 32, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    (fused(c) * r).sum().backward()
    (plain(c) * r).sum().backward()
    for (name, a), (_, b) in zip(fused.named_parameters(), plain.named_parameters()):
        torch.testing.assert_close(a.grad, b.grad, msg=name)

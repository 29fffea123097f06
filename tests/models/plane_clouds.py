"""Surface-like test clouds shared by the network tests."""

import torch


def plane_clouds(b: int = 2, n: int = 300, seed: int = 0, dtype=torch.float32) -> torch.Tensor:
    """Points on a few random planes, in [-1, 1] (surface-like, as lidar submaps)."""
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(b):
        u = torch.rand(n, 2, generator=g) * 2 - 1
        basis = torch.linalg.qr(torch.randn(3, 3, generator=g))[0]
        plane = torch.randint(0, 3, (n,), generator=g)
        offs = (torch.rand(3, generator=g) - 0.5)[plane]
        p = u[:, :1] * basis[0] + u[:, 1:] * basis[1] + offs[:, None] * basis[2]
        out.append(p / p.abs().max())
    return torch.stack(out).to(dtype)

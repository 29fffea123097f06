"""A packed ensemble trains each member with its own loss on its part of the descriptor."""

from __future__ import annotations

import torch
from torch import nn

from ualpr.data.sets import load_training_set
from ualpr.training.distributed import DistContext
from ualpr.training.losses import BatchHardTripletLoss
from ualpr.training.mining import GeographicMasks
from ualpr.training.sampler import PairBatchSampler
from ualpr.training.trainer import compute_loss


class _Grouped(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(3, 16), nn.ReLU(), nn.Linear(16, 12))

    def forward(self, clouds: torch.Tensor) -> torch.Tensor:
        return self.mlp(clouds).amax(dim=1)


def test_loss_and_stats_are_the_mean_over_members(tiny_world) -> None:
    ts = load_training_set(tiny_world.root / "training_queries_tiny.pickle")
    masks = GeographicMasks(ts)
    sampler = PairBatchSampler(masks, len(ts), batch_size=16, seed=0)
    sampler.set_epoch(1)
    labels = torch.tensor(sampler.global_batches()[0])
    clouds = torch.rand(len(labels), 64, 3, generator=torch.Generator().manual_seed(1)) * 2 - 1
    loss_fn = BatchHardTripletLoss(margin=0.2)
    torch.manual_seed(0)
    net = _Grouped()
    loss, stats = compute_loss(net, clouds, labels, masks, loss_fn, DistContext(), members=3)
    pos, neg = masks(labels)
    emb = net(clouds)
    parts = [loss_fn(emb[:, 4 * g:4 * (g + 1)], pos, neg) for g in range(3)]  # by hand
    assert torch.allclose(loss, sum(p[0] for p in parts) / 3)
    for key in stats:
        assert abs(stats[key] - sum(p[1][key] for p in parts) / 3) < 1e-6, key
    whole, _ = loss_fn(emb, pos, neg)
    assert not torch.allclose(loss, whole)  # not one loss on the joined descriptor

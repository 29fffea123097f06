"""Losses behind one interface: `loss(embeddings, positives_mask, negatives_mask) -> (loss, stats)`.

Masks come from geography (`mining.GeographicMasks`), so any loss can be swapped in without the
trainer knowing how it mines. The batch-hard triplet loss is MinkLoc3D's: Euclidean distance on
unnormalised descriptors, margin 0.2, hardest positive and hardest negative per anchor, averaged
over the triplets that still violate the margin (pytorch-metric-learning's TripletMarginLoss with
an AvgNonZeroReducer). `swap=True`, as in the released code, also lets the positive's distance
to the negative count when it is smaller.
"""

from __future__ import annotations

from typing import Protocol

import torch
from pytorch_metric_learning import distances, losses, reducers

from ualpr.training.mining import batch_hard_triplets


class MaskedLoss(Protocol):
    def __call__(
        self, embeddings: torch.Tensor, positives_mask: torch.Tensor, negatives_mask: torch.Tensor
    ) -> tuple[torch.Tensor, dict[str, float]]: ...


class BatchHardTripletLoss:
    """Batch-hard triplet loss; stats: non-zero-triplet fraction, mean pos/neg distances, norms."""

    def __init__(self, margin: float = 0.2, swap: bool = True) -> None:
        self.margin = margin
        self.swap = swap
        self.distance = distances.LpDistance(normalize_embeddings=False, p=2, power=1)
        self.loss_fn = losses.TripletMarginLoss(
            margin=margin, swap=swap, distance=self.distance,
            reducer=reducers.AvgNonZeroReducer(),
        )

    def __call__(
        self, embeddings: torch.Tensor, positives_mask: torch.Tensor, negatives_mask: torch.Tensor
    ) -> tuple[torch.Tensor, dict[str, float]]:
        with torch.no_grad():
            dist = self.distance(embeddings.detach().float())
        triplets = batch_hard_triplets(dist, positives_mask, negatives_mask)
        loss = self.loss_fn(embeddings, indices_tuple=triplets.as_tuple())
        neg_dist = triplets.negative_dist
        if self.swap and len(triplets.anchors):
            neg_dist = torch.minimum(neg_dist, dist[triplets.positives, triplets.negatives])
        violation = triplets.positive_dist - neg_dist + self.margin
        n = int(len(triplets.anchors))
        non_zero = int((violation > 0).sum())
        stats = {
            "loss": float(loss.detach()),
            "num_triplets": float(n),
            "num_non_zero_triplets": float(non_zero),
            "non_zero_rate": non_zero / n if n else 0.0,
            "mean_pos_dist": float(triplets.positive_dist.mean()) if n else 0.0,
            "mean_neg_dist": float(triplets.negative_dist.mean()) if n else 0.0,
            "embedding_norm": float(embeddings.detach().norm(dim=1).mean()),
        }
        return loss, stats


def build_loss(name: str, margin: float, swap: bool) -> MaskedLoss:
    """The loss a config names (only the batch-hard triplet loss for now)."""
    if name == "batch_hard_triplet":
        return BatchHardTripletLoss(margin=margin, swap=swap)
    raise ValueError(f"unknown loss {name!r}")

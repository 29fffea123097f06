"""Geographic mining: positives and negatives come from where submaps were taken, not labels.

For a batch of training-tuple indices, `positives_mask[i, j]` says that submap j lies within the
positive radius of submap i (the tuples' `positives`, 10 m) and `negatives_mask[i, j]` that it lies
beyond the non-negative radius (not in `non_negatives`, 50 m). Pairs in between are neither, and
a submap is never its own positive or negative. Batch-hard mining then picks, per anchor, the
farthest positive and the nearest negative in descriptor space, as MinkLoc3D does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ualpr.data.sets import TrainingSet


class GeographicMasks:
    """Builds positive / negative masks for batches of tuple indices of one training set."""

    def __init__(self, training_set: TrainingSet) -> None:
        n = len(training_set)
        self._positives = [np.asarray(training_set.tuples[i].positives, np.int64) for i in range(n)]
        self._non_negatives = [
            np.asarray(training_set.tuples[i].non_negatives, np.int64) for i in range(n)
        ]

    def positives_of(self, index: int) -> np.ndarray:
        return self._positives[index]

    def __call__(self, labels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Bool masks (B, B) for the tuple indices `labels` (B,), on the labels' device."""
        lab = labels.detach().cpu().numpy().astype(np.int64)
        pos = np.stack([np.isin(lab, self._positives[i]) for i in lab])
        non_neg = np.stack([np.isin(lab, self._non_negatives[i]) for i in lab])
        same = lab[:, None] == lab[None, :]
        pos &= ~same
        neg = ~non_neg & ~same
        return (torch.from_numpy(pos).to(labels.device), torch.from_numpy(neg).to(labels.device))


@dataclass
class Triplets:
    """Batch-hard triplets: one per anchor that has both a positive and a negative in the batch."""

    anchors: torch.Tensor
    positives: torch.Tensor
    negatives: torch.Tensor
    positive_dist: torch.Tensor  # d(anchor, hardest positive), detached
    negative_dist: torch.Tensor  # d(anchor, hardest negative), detached

    def as_tuple(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return self.anchors, self.positives, self.negatives


def batch_hard_triplets(
    dist: torch.Tensor, positives_mask: torch.Tensor, negatives_mask: torch.Tensor
) -> Triplets:
    """Hardest positive (largest distance) and hardest negative (smallest) per anchor row."""
    dist = dist.detach()
    big = torch.finfo(dist.dtype).max
    pos_dist, pos_idx = torch.where(positives_mask, dist, torch.full_like(dist, -1.0)).max(dim=1)
    neg_dist, neg_idx = torch.where(negatives_mask, dist, torch.full_like(dist, big)).min(dim=1)
    keep = positives_mask.any(dim=1) & negatives_mask.any(dim=1)
    anchors = torch.nonzero(keep).flatten()
    return Triplets(anchors, pos_idx[anchors], neg_idx[anchors], pos_dist[anchors],
                    neg_dist[anchors])

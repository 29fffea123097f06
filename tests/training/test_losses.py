"""The batch-hard triplet loss against a direct computation, and the geographic masks."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ualpr.data.sets import load_training_set
from ualpr.training.losses import BatchHardTripletLoss, build_loss
from ualpr.training.mining import GeographicMasks, batch_hard_triplets


def _direct(emb: torch.Tensor, pos: torch.Tensor, neg: torch.Tensor, margin: float, swap: bool):
    """Per anchor: farthest positive, nearest negative, hinge; mean over non-zero hinges."""
    losses = []
    for a in range(len(emb)):
        p_idx = [j for j in range(len(emb)) if pos[a, j]]
        n_idx = [j for j in range(len(emb)) if neg[a, j]]
        if not p_idx or not n_idx:
            continue
        d = lambda i, j: torch.sqrt(((emb[i] - emb[j]) ** 2).sum())  # noqa: E731
        p = max(p_idx, key=lambda j: float(d(a, j)))
        n = min(n_idx, key=lambda j: float(d(a, j)))
        d_an = torch.minimum(d(a, n), d(p, n)) if swap else d(a, n)
        losses.append(torch.relu(d(a, p) - d_an + margin))
    nz = [v for v in losses if v > 0]
    return (torch.stack(nz).mean() if nz else torch.tensor(0.0)), len(losses), len(nz)


def _random_masks(b: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    r = torch.rand(b, b, generator=g)
    r = (r + r.T) / 2
    pos, neg = r < 0.25, r > 0.55
    eye = torch.eye(b, dtype=torch.bool)
    return pos & ~eye, neg & ~eye


@pytest.mark.parametrize("swap", [False, True])
def test_loss_matches_direct_batch_hard_computation(swap: bool) -> None:
    torch.manual_seed(0)
    # Four places of three submaps; noise that grows along the batch makes some anchors satisfy
    # the margin and others violate it.
    group = torch.arange(12) // 3
    noise = torch.linspace(0.01, 0.3, 12)[:, None]
    emb = torch.randn(4, 5)[group] * 0.6 + torch.randn(12, 5) * noise
    same = group[:, None] == group[None]
    eye = torch.eye(12, dtype=torch.bool)
    pos, neg = same & ~eye, ~same
    neg[0, 11] = neg[11, 0] = False  # neither positive nor negative
    loss, stats = BatchHardTripletLoss(margin=0.2, swap=swap)(emb, pos, neg)
    want, n_trip, n_nz = _direct(emb, pos, neg, 0.2, swap)
    assert 0 < n_nz < n_trip  # the case exercises the non-zero averaging
    torch.testing.assert_close(loss, want, rtol=1e-5, atol=1e-6)
    assert stats["num_triplets"] == n_trip and stats["num_non_zero_triplets"] == n_nz
    assert stats["non_zero_rate"] == pytest.approx(n_nz / n_trip)


def test_distances_are_euclidean_on_unnormalised_embeddings() -> None:
    emb = torch.tensor([[0.0, 0.0], [3.0, 4.0], [0.0, 10.0]])
    pos = torch.tensor([[0, 1, 0], [1, 0, 0], [0, 0, 0]], dtype=torch.bool)
    neg = torch.tensor([[0, 0, 1], [0, 0, 1], [1, 1, 0]], dtype=torch.bool)
    loss, stats = BatchHardTripletLoss(margin=0.2, swap=False)(emb, pos, neg)
    # anchor 0: d_ap 5, d_an 10 -> 0; anchor 1: d_ap 5, d_an sqrt(9 + 36) -> 0.
    assert float(loss) == 0.0 and stats["non_zero_rate"] == 0.0
    assert stats["mean_pos_dist"] == pytest.approx(5.0)
    assert stats["mean_neg_dist"] == pytest.approx((10.0 + 45 ** 0.5) / 2)
    loss, _ = BatchHardTripletLoss(margin=6.0, swap=False)(emb, pos, neg)
    assert float(loss) == pytest.approx(((5 - 10 + 6) + (5 - 45 ** 0.5 + 6)) / 2)


def test_loss_gradient_flows_and_no_triplets_gives_zero() -> None:
    emb = torch.randn(6, 4, requires_grad=True)
    pos, neg = _random_masks(6, 3)
    loss, _ = build_loss("batch_hard_triplet", 0.2, True)(emb * 0.01, pos, neg)
    loss.backward()
    assert emb.grad is not None and emb.grad.abs().sum() > 0
    none = torch.zeros(6, 6, dtype=torch.bool)
    loss, stats = BatchHardTripletLoss()(emb, none, none)
    assert float(loss.detach()) == 0.0 and stats["num_triplets"] == 0


def test_batch_hard_picks_farthest_positive_and_nearest_negative() -> None:
    dist = torch.tensor([[0.0, 1.0, 2.0, 3.0, 4.0],
                         [1.0, 0.0, 1.0, 1.0, 1.0],
                         [2.0, 1.0, 0.0, 1.0, 1.0],
                         [3.0, 1.0, 1.0, 0.0, 1.0],
                         [4.0, 1.0, 1.0, 1.0, 0.0]])
    pos = torch.zeros(5, 5, dtype=torch.bool)
    neg = torch.zeros(5, 5, dtype=torch.bool)
    pos[0, [1, 2]] = True
    neg[0, [3, 4]] = True
    pos[1, 0] = True  # anchor 1 has no negative: no triplet
    t = batch_hard_triplets(dist, pos, neg)
    assert t.anchors.tolist() == [0] and t.positives.tolist() == [2]
    assert t.negatives.tolist() == [3]


def test_geographic_masks_follow_the_tuples(tiny_world) -> None:
    ts = load_training_set(tiny_world.root / "training_queries_tiny.pickle")
    masks = GeographicMasks(ts)
    labels = torch.tensor([0, 1, 2, 40, 41, 60, 79, 0])
    pos, neg = masks(labels)
    xy = np.array([ts.tuples[int(i)].position for i in labels])
    d = np.linalg.norm(xy[:, None] - xy[None], axis=2)
    same = labels[:, None] == labels[None]
    assert torch.equal(pos, torch.from_numpy(d <= 10.0) & ~same)
    assert torch.equal(neg, torch.from_numpy(d > 50.0) & ~same)
    assert not (pos & neg).any()

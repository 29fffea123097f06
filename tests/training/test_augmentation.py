"""Augmentation really runs: the model's training inputs differ from the raw clouds."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from ualpr.data.clouds import load_cloud
from ualpr.data.sets import load_training_set
from ualpr.models import build_model
from ualpr.training.augmentation import TrainAugmentation, remove_random_block
from ualpr.training.config import AugmentationConfig, parse_config
from ualpr.training.mining import GeographicMasks
from ualpr.training.sampler import PairBatchSampler
from ualpr.training.trainer import train

TINY_MODEL = {"name": "pointnetvlad", "kwargs": {
    "feature_size": 16, "clusters": 4, "output_dim": 8,
    "input_transform": False, "feature_transform": False}}


def _cfg(**aug) -> dict:
    return {"seed": 0, "device": "cpu", "data": {"training_set": "tiny"}, "model": TINY_MODEL,
            "train": {"epochs": 1, "batch_size": 8, "lr": 1e-3}, "augmentation": aug,
            "tensorboard": False}


class _Spy(nn.Module):
    """Records every batch the trainer feeds the network."""

    def __init__(self) -> None:
        super().__init__()
        self.inner = build_model(TINY_MODEL["name"], **TINY_MODEL["kwargs"])
        self.seen: list[torch.Tensor] = []

    def forward(self, clouds: torch.Tensor) -> torch.Tensor:
        self.seen.append(clouds.detach().clone())
        return self.inner(clouds)


def _run_spy(world, tmp_path, **aug) -> tuple[_Spy, list[list[int]], dict[int, np.ndarray]]:
    """Train one epoch with a spy model; also return the epoch's batches and the raw clouds."""
    spy = _Spy()
    cfg = parse_config(_cfg(**aug))
    train(cfg, world.root, tmp_path / "run", progress=False, model_factory=lambda: spy)
    ts = load_training_set(world.root / "training_queries_tiny.pickle")
    sampler = PairBatchSampler(GeographicMasks(ts), len(ts), batch_size=8, seed=0)
    sampler.set_epoch(1)
    raw = {i: load_cloud(ts.root, t.rel_scan_filepath) for i, t in ts.tuples.items()}
    return spy, sampler.global_batches(), raw


def test_training_batches_are_augmented(tiny_world, tmp_path) -> None:
    spy, batches, raw = _run_spy(tiny_world, tmp_path)
    assert len(spy.seen) == len(batches)
    with_removed = 0
    for seen, batch in zip(spy.seen, batches):
        for cloud, index in zip(seen.numpy(), batch):
            original = raw[index]
            assert not np.allclose(cloud, original)
            kept = np.abs(cloud).sum(axis=1) > 0.05
            # Small transforms only (rotation <= 5 deg, jitter, translation), unless flipped.
            d = np.abs(cloud[kept] - original[kept]).mean()
            flipped = np.abs(cloud[kept] - original[kept] * [-1, 1, 1]).mean()
            flipped_y = np.abs(cloud[kept] - original[kept] * [1, -1, 1]).mean()
            assert min(d, flipped, flipped_y) < 0.15
            with_removed += int((~kept).any())
    assert with_removed > 0  # point / block removal happened


def test_disabled_augmentation_feeds_raw_clouds(tiny_world, tmp_path) -> None:
    spy, batches, raw = _run_spy(tiny_world, tmp_path, enabled=False)
    for seen, batch in zip(spy.seen, batches):
        for cloud, index in zip(seen.numpy(), batch):
            assert np.array_equal(cloud, raw[index])


def test_per_sample_and_per_batch_transforms_and_their_seeding() -> None:
    aug = TrainAugmentation(AugmentationConfig(), seed=5)
    clouds = torch.rand(6, 500, 3) * 2 - 1
    a = aug(clouds, epoch=1, step=0)
    assert torch.equal(a, aug(clouds, epoch=1, step=0))
    assert not torch.equal(a, aug(clouds, epoch=2, step=0))
    assert not torch.equal(clouds, a)
    # Global-batch positions seed the per-sample randomness: a slice augmented with its offset
    # equals the same rows of the whole batch, so DDP processes reproduce one process.
    torch.testing.assert_close(aug(clouds[3:], epoch=1, step=0, offset=3), a[3:])
    # The transform is small: apart from removed points, coordinates move by rotation/flip/jitter.
    kept = (a.abs().sum(-1) > 1e-6)
    assert kept.float().mean() > 0.5
    flat = TrainAugmentation(AugmentationConfig(rotation_deg=0, flip_p=0), seed=5)
    b = flat(clouds, epoch=1, step=0)
    keep = b.abs().sum(-1) > 0.1
    d = (b - clouds)[keep]
    # jitter <= 0.002 plus one translation per cloud (sigma 0.01): differences are tiny
    assert d.abs().max() < 0.1 and d.abs().max() > 0


def test_block_removal_zeroes_a_rectangle() -> None:
    rng = np.random.default_rng(0)
    cloud = rng.uniform(-1, 1, (2000, 3)).astype(np.float32)
    before = cloud.copy()
    remove_random_block(cloud, rng, p=1.0)
    gone = np.all(cloud == 0, axis=1)
    assert 0.01 * len(cloud) < gone.sum() < 0.4 * len(cloud)
    xy = before[gone, :2]
    box_lo, box_hi = xy.min(0), xy.max(0)
    inside = np.all((before[:, :2] > box_lo) & (before[:, :2] < box_hi), axis=1)
    assert np.all(gone[inside])  # everything strictly inside the removed box is gone
    untouched = cloud.copy()
    remove_random_block(untouched, rng, p=0.0)
    assert np.array_equal(untouched, cloud)


@pytest.mark.parametrize("flip_p", [0.0, 0.25])
def test_batch_transform_is_a_rotation_about_z_maybe_flipped(flip_p: float) -> None:
    aug = TrainAugmentation(AugmentationConfig(flip_p=flip_p), seed=0)
    dets = []
    for step in range(200):
        m = aug.batch_transform(np.random.default_rng([0, 1, step, 1]))
        assert np.allclose(m @ m.T, np.eye(3)) and m[2, 2] == 1.0
        angle = np.degrees(np.arccos(np.clip(abs(m[0, 0]), -1, 1)))
        assert angle <= 5.0 + 1e-9
        dets.append(np.linalg.det(m))
    flipped = np.mean(np.array(dets) < 0)
    assert flipped == 0.0 if flip_p == 0 else 0.35 < flipped < 0.65


def test_per_sample_yaw_turns_each_cloud_by_its_own_angle() -> None:
    """`sample_yaw_deg`: each cloud is the default augmentation of itself, turned about z by
    an angle of its own (its own generator stream, so 0 leaves every other draw as before)."""
    from ualpr.training.augmentation import rotation_z

    clouds = torch.rand(6, 300, 3) * 2 - 1
    base = AugmentationConfig(rotation_deg=0, flip_p=0)
    plain = TrainAugmentation(base, seed=3)(clouds, epoch=2, step=1)
    off = TrainAugmentation(base.model_copy(update={"sample_yaw_deg": 0.0}), seed=3)
    assert torch.equal(off(clouds, epoch=2, step=1), plain)
    full = TrainAugmentation(base.model_copy(update={"sample_yaw_deg": 180.0}), seed=3)
    turned = full(clouds, epoch=2, step=1)
    angles = []
    for i in range(6):
        # brute force: the angle of the 2-D rotation taking the plain cloud to the turned one
        p, q = plain[i, :, :2].double().numpy(), turned[i, :, :2].double().numpy()
        angle = np.arctan2((p[:, 0] * q[:, 1] - p[:, 1] * q[:, 0]).sum(), (p * q).sum())
        np.testing.assert_allclose(q, p @ rotation_z(angle)[:2, :2].T, atol=1e-5)
        np.testing.assert_allclose(turned[i, :, 2], plain[i, :, 2], atol=1e-6)  # z unchanged
        angles.append(angle)
    assert len({round(a, 3) for a in angles}) == 6  # one angle per cloud
    assert max(abs(a) for a in angles) > np.pi / 4  # not the default +-5 degrees
    # global-batch positions seed it: a slice with its offset equals the whole batch's rows
    torch.testing.assert_close(full(clouds[2:], epoch=2, step=1, offset=2), turned[2:])
    with pytest.raises(ValueError):
        AugmentationConfig(sample_yaw_deg=190)

"""Training augmentation as in MinkLoc3D, applied for real and reproducibly.

Per sample (in this order): jitter (Gaussian sigma 0.001 clipped at 0.002), random point removal
(a uniform 0-10 % of points moved to the origin, which keeps every cloud at P points), translation
(Gaussian, sigma 0.01 per axis, as the released `RandomTranslation`), random block removal (with
p 0.4 the points inside a random x-y rectangle covering 2-33 % of the cloud's extent are moved to
the origin). Per batch: one rotation about z (uniform +-5 deg) and, with p 0.25 each, a flip of x or
of y. Optionally (`sample_yaw_deg`, off by default) a rotation about z per sample, from its own
generator stream: 180 gives full-yaw training for scans in the sensor frame, where a revisit
driven the other way is a half turn. The released code built its per-sample transform but never
applied it; here the trainer calls
`TrainAugmentation.__call__` on every training batch and a test checks the model sees the result.

Randomness comes from Generators seeded with (seed, epoch, step, position in the global batch),
so a batch is augmented the same way in one process or split over several, and after a resume.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ualpr.training.config import AugmentationConfig

_SAMPLE, _BATCH, _YAW = 0, 1, 2  # generator streams (the yaw has its own: off, it draws none)


def jitter(cloud: np.ndarray, rng: np.random.Generator, sigma: float, clip: float) -> np.ndarray:
    return cloud + np.clip(rng.normal(0.0, sigma, cloud.shape), -clip, clip).astype(cloud.dtype)


def remove_random_points(cloud: np.ndarray, rng: np.random.Generator, max_ratio: float) -> None:
    """Move a random fraction in [0, max_ratio] of the points to the origin (in place)."""
    n = len(cloud)
    k = int(n * rng.uniform(0.0, max_ratio))
    if k:
        cloud[rng.choice(n, size=k, replace=False)] = 0.0


def translate(cloud: np.ndarray, rng: np.random.Generator, sigma: float) -> np.ndarray:
    return cloud + (sigma * rng.standard_normal(3)).astype(cloud.dtype)


def remove_random_block(
    cloud: np.ndarray, rng: np.random.Generator, p: float,
    scale: tuple[float, float] = (0.02, 0.33), ratio: tuple[float, float] = (0.3, 3.3),
) -> None:
    """With probability p, move the points in a random x-y rectangle to the origin (in place)."""
    if rng.random() >= p:
        return
    lo, hi = cloud[:, :2].min(axis=0), cloud[:, :2].max(axis=0)
    span = hi - lo
    area = rng.uniform(*scale) * span[0] * span[1]
    aspect = rng.uniform(*ratio)
    h, w = math.sqrt(area * aspect), math.sqrt(area / aspect)
    x = lo[0] + rng.random() * (span[0] - w)
    y = lo[1] + rng.random() * (span[1] - h)
    inside = ((cloud[:, 0] > x) & (cloud[:, 0] < x + w)
              & (cloud[:, 1] > y) & (cloud[:, 1] < y + h))
    cloud[inside] = 0.0


def rotation_z(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class TrainAugmentation:
    """Augments a training batch (B, P, 3) on the CPU before it goes to the device."""

    def __init__(self, cfg: AugmentationConfig, seed: int) -> None:
        self.cfg = cfg
        self.seed = seed

    def sample(self, cloud: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        c = self.cfg
        cloud = jitter(cloud, rng, c.jitter_sigma, c.jitter_clip)
        remove_random_points(cloud, rng, c.remove_points_max)
        cloud = translate(cloud, rng, c.translation_sigma)
        remove_random_block(cloud, rng, c.block_removal_p)
        return cloud

    def sample_yaw(self, epoch: int, step: int, position: int) -> np.ndarray:
        """The rotation about z of one cloud, uniform within +-`sample_yaw_deg` (180: any
        heading, so a place driven the other way looks like a place seen before)."""
        rng = np.random.default_rng([self.seed, epoch, step, _YAW, position])
        limit = math.radians(self.cfg.sample_yaw_deg)
        return rotation_z(rng.uniform(-limit, limit))

    def batch_transform(self, rng: np.random.Generator) -> np.ndarray:
        """One 3x3 matrix for the whole batch: rotation about z, then an optional x or y flip."""
        c = self.cfg
        matrix = rotation_z(math.radians(rng.uniform(-c.rotation_deg, c.rotation_deg)))
        r = rng.random()
        if r < c.flip_p:
            matrix = np.diag([-1.0, 1.0, 1.0]) @ matrix
        elif r < 2 * c.flip_p:
            matrix = np.diag([1.0, -1.0, 1.0]) @ matrix
        return matrix

    def __call__(
        self, clouds: torch.Tensor, epoch: int, step: int, offset: int = 0
    ) -> torch.Tensor:
        """Augmented copy of `clouds`; `offset`: the first cloud's position in the global batch."""
        if not self.cfg.enabled:
            return clouds
        out = clouds.detach().cpu().numpy().astype(np.float32, copy=True)
        for i in range(len(out)):
            rng = np.random.default_rng([self.seed, epoch, step, _SAMPLE, offset + i])
            out[i] = self.sample(out[i], rng)
            if self.cfg.sample_yaw_deg > 0:
                out[i] = out[i] @ self.sample_yaw(epoch, step, offset + i).T.astype(np.float32)
        matrix = self.batch_transform(np.random.default_rng([self.seed, epoch, step, _BATCH]))
        out = out @ matrix.T.astype(np.float32)
        return torch.from_numpy(np.ascontiguousarray(out, dtype=np.float32))

"""A tiny place-consistent world for training tests, independent of the world generator.

Random blobs (trees, boxes, walls) stand along a 2-D road; a submap is the blob points within
R metres of a pose, centred on the pose and divided by R, so submaps taken near the same place
share their structure and far-apart ones do not. Two runs drive the road with different lateral
offsets and point sampling; training tuples come from `ualpr.data.build.build_training_tuples`
(10 m / 50 m), as for any benchmark folder.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from ualpr.data.build import build_training_tuples
from ualpr.data.formats import write_mulran_npy, write_pointnetvlad_bin, write_training_pickle
from ualpr.data.sets import Submap


@dataclass
class TinyWorld:
    root: Path
    name: str
    submaps: list[Submap]
    run_of: np.ndarray  # run index of each submap


def _world_points(rng: np.random.Generator, length: float, per_blob: int = 400) -> np.ndarray:
    blobs = []
    n_blobs = int(length / 3)
    for _ in range(n_blobs):
        c = np.array([rng.uniform(-10, length + 10), rng.uniform(-30, 30), 0.0])
        size = rng.uniform([0.3, 0.3, 1.0], [4.0, 4.0, 8.0])
        pts = rng.uniform(-0.5, 0.5, (per_blob, 3)) * size + c
        pts[:, 2] = np.abs(pts[:, 2] - c[2]) + 0.0
        blobs.append(pts)
    return np.concatenate(blobs)


def make_tiny_world(
    folder: Path, *, length: float = 300.0, spacing: float = 5.0, points: int = 256,
    fmt: str = "npy", runs: int = 2, train_runs: int | None = None, seed: int = 0,
    radius: float = 25.0, name: str = "tiny",
) -> TinyWorld:
    """Write submaps and `training_queries_<name>.pickle` (from the first `train_runs` runs)."""
    rng = np.random.default_rng(seed)
    world = _world_points(rng, length)
    submaps, run_of = [], []
    for r in range(runs):
        # Each run sees a changed world (a fifth of the blobs gone) from shifted, turned poses,
        # over a ground plane that carries no place information: nuisances to learn away.
        present = world[rng.random(len(world) // 400).repeat(400)[: len(world)] > 0.2]
        xs = np.arange(0.0, length, spacing) + rng.uniform(0, spacing)
        for k, x in enumerate(xs):
            pose = np.array([x, rng.normal(0, 2.0), 0.0])
            near = np.abs(present[:, :2] - pose[:2]).max(axis=1) < radius
            pts = present[near]
            pts = pts[rng.choice(len(pts), points - points // 3, replace=len(pts) < points)]
            ground = np.c_[rng.uniform(-radius, radius, (points // 3, 2)) + pose[:2],
                           rng.normal(0, 0.1, points // 3)]
            pts = np.concatenate([pts, ground]) - pose + rng.normal(0, 0.05, (points, 3))
            yaw = np.radians(rng.normal(0, 5.0))
            c, s_ = np.cos(yaw), np.sin(yaw)
            pts = pts @ np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1]]).T / radius
            stamp = 1_000_000 * (r + 1) + k
            rel = f"run{r}/{stamp}.{fmt}"
            if fmt == "bin":
                write_pointnetvlad_bin(folder / rel, np.clip(pts, -1, 1))
            else:
                write_mulran_npy(folder / rel, pts * radius)  # metres, like MulRan
            submaps.append(Submap(rel, float(x), float(pose[1]), float(stamp)))
            run_of.append(r)
    n_train = sum(1 for r in run_of if r < (runs if train_runs is None else train_runs))
    write_training_pickle(folder / f"training_queries_{name}.pickle",
                          build_training_tuples(submaps[:n_train], 10.0, 50.0))
    return TinyWorld(folder, name, submaps, np.array(run_of))


@pytest.fixture
def tiny_world(tmp_path: Path) -> TinyWorld:
    return make_tiny_world(tmp_path / "bench", length=200.0, points=128)

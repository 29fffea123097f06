"""End to end: a short CPU training run beats the untrained network's Recall@1 by a wide margin.

The environment is the tests' tiny world (conftest.py): three runs of one road through changed
blobs, shifted and turned poses and uninformative ground; runs 0 and 1 give the training tuples,
run 2 (never trained on) queries run 0's database. Recall@1 uses exact cosine nearest neighbours
and counts a query correct when its top-1 lies within 10 m. The world generator's smoke worlds
can replace this world once `ualpr generate` lands (see docs/training.md).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import make_tiny_world

from ualpr.data.clouds import load_cloud
from ualpr.models import build_model
from ualpr.training import load_trained_model, parse_config, train

MODEL = {"name": "pointnetvlad", "kwargs": {
    "feature_size": 32, "clusters": 8, "output_dim": 32,
    "input_transform": False, "feature_transform": False}}


def _recall_at_1(model: torch.nn.Module, world, db_run: int = 0, query_run: int = 2) -> float:
    db = np.flatnonzero(world.run_of == db_run)
    queries = np.flatnonzero(world.run_of == query_run)

    def embed(idx: np.ndarray) -> torch.Tensor:
        clouds = torch.stack([torch.from_numpy(load_cloud(world.root, world.submaps[i].path))
                              for i in idx])
        with torch.no_grad():
            return torch.nn.functional.normalize(model(clouds), dim=1)

    top1 = (embed(queries) @ embed(db).T).argmax(dim=1).numpy()
    xy = np.array([[s.northing, s.easting] for s in world.submaps])
    return float((np.linalg.norm(xy[queries] - xy[db[top1]], axis=1) <= 10.0).mean())


@pytest.mark.slow
def test_short_training_beats_untrained_recall(tmp_path) -> None:
    world = make_tiny_world(tmp_path / "bench", length=300.0, points=256, runs=3, train_runs=2)
    cfg = parse_config({
        "seed": 0, "device": "cpu", "data": {"training_set": "tiny"}, "model": MODEL,
        "train": {"epochs": 10, "batch_size": 16, "batch_size_limit": 64, "lr": 1e-3,
                  "weight_decay": 1e-4},
        "tensorboard": False,
    })
    torch.manual_seed(cfg.seed)  # the same initial weights the run starts from
    untrained = _recall_at_1(build_model(MODEL["name"], **MODEL["kwargs"]).eval(), world)
    train(cfg, world.root, tmp_path / "run", progress=False)
    trained = _recall_at_1(load_trained_model(tmp_path / "run"), world)
    print(f"Recall@1 untrained {untrained:.3f} -> trained {trained:.3f}")
    assert trained >= untrained + 0.15 and trained >= 1.6 * untrained, (untrained, trained)

"""Deep Ensembles need members that differ: each trains with its own seed (weights, data order)."""

from __future__ import annotations

import torch
import yaml

from ualpr.methods import TrainRequest, method_class
from ualpr.methods.ensemble import member_runs

TINY = {"seed": 7, "device": "cpu", "data": {"training_set": "tiny"},
        "model": {"name": "pointnetvlad", "kwargs": {
            "feature_size": 16, "clusters": 4, "output_dim": 8,
            "input_transform": False, "feature_transform": False, "dropout": 0.0}},
        "train": {"epochs": 1, "batch_size": 8, "batch_size_limit": 16, "lr": 1e-3,
                  "weight_decay": 1e-4, "milestones": [1], "gamma": 0.5},
        "keep_checkpoints": 1, "tensorboard": False}


def test_members_are_trained_with_their_own_seeds_and_disagree(tiny_world, tmp_path):
    config = tmp_path / "train.yaml"
    config.write_text(yaml.safe_dump(TINY))
    ensemble = method_class("ensemble")
    runs = ensemble.train_runs(TrainRequest(
        data=tiny_world.root, out=tmp_path / "ens", config=config, progress=False,
        method_train={"members": 2}))
    seeds = [yaml.safe_load((r / "config.yaml").read_text())["seed"]
             for r in member_runs(runs)]
    assert len(set(seeds)) == 2 and seeds[0] == TINY["seed"]
    method = ensemble.from_runs(runs)
    weights = [dict(m.named_parameters()) for m in method.members]
    for name in weights[0]:
        assert not torch.equal(weights[0][name], weights[1][name]), name
    clouds = torch.rand(6, 128, 3) * 2 - 1
    emb = method.embed(clouds)
    assert emb.mean.shape[0] == 2
    spread = torch.nn.functional.normalize(emb.mean, dim=-1).var(dim=0).mean(dim=-1)
    assert (spread > 1e-4).all()  # every cloud gets different descriptors from the members

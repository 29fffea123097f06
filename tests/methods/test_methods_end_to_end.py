"""End to end on a smoke world: train and evaluate all five methods through the CLI.

One environment of the smoke worlds (`configs/worlds/smoke.yaml`, with denser submaps so the
metrics rest on more queries), the smoke MinkLoc3D and a few CPU epochs. Checks that every
method's native and similarity-based uncertainties reach the per-query table finite, that the
methods with their own uncertainty report it, and that Standard learns the training environment.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from ualpr.cli import main
from ualpr.evaluation.table import QueryTable

REPO = Path(__file__).resolve().parents[2]
ENV = "smoke_town"


def _configs(tmp: Path) -> tuple[Path, Path]:
    world = yaml.safe_load((REPO / "configs/worlds/smoke.yaml").read_text())
    env = next(e for e in world["environments"] if e["name"] == ENV)
    env.pop("insession", None)
    env["cross_run"].update(train_spacing_m=7.5, test_spacing_m=7.5)
    world["environments"] = [env]
    train = yaml.safe_load((REPO / "configs/train/minkloc3d_smoke.yaml").read_text())
    train.update(device="cpu", tensorboard=False, keep_checkpoints=1)
    train["data"]["training_set"] = ENV
    train["train"].update(epochs=6, milestones=[5])
    paths = tmp / "world.yaml", tmp / "train.yaml"
    for p, cfg in zip(paths, (world, train)):
        p.write_text(yaml.safe_dump(cfg))
    return paths


def _method_yaml(tmp: Path, name: str, options: dict, train: dict) -> str:
    path = tmp / f"{name}.yaml"
    path.write_text(yaml.safe_dump({"method": name, "options": options, "train": train}))
    return str(path)


@pytest.mark.slow
def test_all_five_methods_train_and_evaluate(tmp_path: Path) -> None:
    world, train_cfg = _configs(tmp_path)
    data, runs, out = tmp_path / "data", tmp_path / "runs", tmp_path / "eval"
    assert main(["generate", "--config", str(world), "--out", str(data)]) == 0
    common = ["--data", str(data), "--no-progress"]
    std = runs / "standard"
    assert main(["train", "--method", "standard", "--config", str(train_cfg), "--out", str(std),
                 *common]) == 0
    dropout_cfg = _method_yaml(tmp_path, "dropout", {"passes": 3}, {"p": 0.5})
    assert main(["train", "--method", dropout_cfg, "--config", str(train_cfg),
                 "--out", str(runs / "dropout"), *common]) == 0
    # member 0 of an ensemble has the standard run's seed: reuse it, train member 1 as its job
    ens_cfg = _method_yaml(tmp_path, "ensemble", {}, {"members": 2})
    assert main(["train", "--method", ens_cfg, "--member", "1", "--config", str(train_cfg),
                 "--out", str(runs / "ensemble"), *common]) == 0
    ppe_cfg = _method_yaml(tmp_path, "ppe", {}, {"epochs": 5, "batch_pairs": 16})
    assert main(["train", "--method", ppe_cfg, "--teacher", str(std),
                 "--out", str(runs / "ppe"), *common]) == 0
    stun_cfg = _method_yaml(tmp_path, "stun", {}, {"epochs": 1, "lr": 1e-4, "batch_size": 16})
    assert main(["train", "--method", stun_cfg, "--teacher", str(std),
                 "--out", str(runs / "stun"), *common]) == 0

    evaluations = {
        "standard": ("standard", [std]),
        "ppe": (ppe_cfg, [runs / "ppe"]),
        "stun": (stun_cfg, [runs / "stun"]),
        "dropout": (dropout_cfg, [runs / "dropout"]),
        "ensemble": (ens_cfg, [std, runs / "ensemble" / "member_1"]),
    }
    metrics = {}
    for name, (spec, run_dirs) in evaluations.items():
        assert main(["evaluate", "--method", spec, "--runs", *map(str, run_dirs),
                     "--data", str(data), "--sets", ENV, "--out", str(out / name),
                     "--cache", str(tmp_path / "cache")]) == 0
        table = QueryTable.from_csv(out / name / ENV / "queries.csv")
        assert len(table) > 50
        assert np.isfinite(table.uncertainty).all(), name
        assert np.isfinite(table.uncertainty_similarity).all(), name
        metrics[name] = json.loads((out / name / ENV / "metrics.json").read_text())
        for key in ("auroc", "auroc_similarity", "recall@1"):
            assert metrics[name][key] is not None, (name, key)
    print({n: (m["recall@1"], m["auroc"], m["auroc_similarity"]) for n, m in metrics.items()})
    # The pipeline learns places: Recall@1 far above chance (1 / 19 database entries per run).
    assert metrics["standard"]["recall@1"] >= 40.0
    # Standard's AuROC on this world after 6 CPU epochs is near 50 (its cosine similarities all
    # lie within 0.99..1.0); it is reported, not asserted, until training spreads descriptors.
    # the methods with their own uncertainty really report it, not the similarity
    for name in ("ppe", "stun"):
        table = QueryTable.from_csv(out / name / ENV / "queries.csv")
        assert not np.allclose(table.uncertainty, table.uncertainty_similarity), name

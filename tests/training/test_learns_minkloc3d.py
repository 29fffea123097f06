"""End to end on the smoke worlds: a short CPU training of MinkLoc3D beats the untrained network.

Both networks are evaluated by the evaluation core on the training environment's cross-run test
set (its test regions, which training never sees).
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from ualpr.data.sets import find_evaluation_sets as find_benchmark_sets
from ualpr.data.synthetic.config import load_config as load_worlds
from ualpr.data.synthetic.generate import generate
from ualpr.methods.evaluate import evaluate_method_on_sets
from ualpr.methods.standard import Standard
from ualpr.models import build_model
from ualpr.training import load_config, load_trained_model, train

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_minkloc3d_learns_on_the_smoke_worlds(tmp_path) -> None:
    data = tmp_path / "data"
    generate(load_worlds(REPO / "configs" / "worlds" / "smoke.yaml"), data, progress=False)
    cfg = load_config(REPO / "configs" / "train" / "minkloc3d_smoke.yaml")
    cfg = cfg.model_copy(update={"device": "cpu", "tensorboard": False})
    sets = find_benchmark_sets(data, [cfg.data.training_set])

    def recall(net: torch.nn.Module, name: str) -> float:
        metrics = evaluate_method_on_sets(Standard([net.eval()]), sets, tmp_path / name)
        return metrics[cfg.data.training_set]["recall@1"]

    torch.manual_seed(cfg.seed)  # the initial weights the training run starts from
    untrained = recall(build_model(cfg.model.name, **cfg.model.kwargs), "untrained")
    train(cfg, data, tmp_path / "run", progress=False)
    trained = recall(load_trained_model(tmp_path / "run"), "trained")
    print(f"MinkLoc3D Recall@1 on {cfg.data.training_set}: untrained {untrained:.1f} -> "
          f"trained {trained:.1f}")
    assert trained >= untrained + 15.0 and trained >= 75.0, (untrained, trained)

"""Helpers of the localisation tests: an untrained smoke network with a known input recipe,
and small simulated raw recordings (KITTI layout) of one loop road."""

from __future__ import annotations

from pathlib import Path

import torch

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def make_run(folder: Path, seed: int = 0, recipe: object | None = None) -> Path:
    """A run folder with an untrained smoke MinkLoc3D and (by default) a sensor-frame recipe."""
    from ualpr.data.recipe import InputRecipe
    from ualpr.models import build_model
    from ualpr.training import load_config
    from ualpr.training.checkpoints import CONFIG_NAME, MODEL_NAME, save_weights

    folder.mkdir(parents=True, exist_ok=True)
    cfg = load_config(CONFIGS / "train" / "minkloc3d_smoke.yaml")
    (folder / CONFIG_NAME).write_text(cfg.to_yaml())
    torch.manual_seed(seed)
    save_weights(folder / MODEL_NAME, build_model(cfg.model.name, **cfg.model.kwargs))
    (recipe if recipe is not None else InputRecipe(source="tests")).write(folder)
    return folder


def write_loop(out: Path, laps: float = 1.3, seed: int = 0) -> Path:
    """A simulated KITTI sequence around a 40 m loop, a scan every 8 m (1.6 s apart)."""
    from ualpr.data.synthetic.lidar import LidarConfig
    from ualpr.data.synthetic.recordings import DriveConfig, simulate_drive, write_kitti

    cfg = DriveConfig(laps=laps, step_m=8.0, speed_mps=5.0)
    lidar = LidarConfig(beams=16, columns=360, mount_height_m=cfg.mount_height_m)
    return write_kitti(out, "00", simulate_drive(cfg, lidar, seed=seed))

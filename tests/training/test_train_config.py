"""Training configs: the shipped ones validate, mistakes become one-line errors naming the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from ualpr.errors import ConfigError
from ualpr.training.config import load_config, parse_config

CONFIGS = sorted((Path(__file__).resolve().parents[2] / "configs" / "train").glob("*.yaml"))
BASE = {"data": {"training_set": "x"}, "model": {"name": "pointnetvlad"},
        "train": {"epochs": 1, "lr": 1e-3}}


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_shipped_configs_validate(path: Path) -> None:
    cfg = load_config(path)
    assert cfg.loss.margin == 0.2 and cfg.augmentation.enabled


def test_paper_configs_carry_the_paper_settings() -> None:
    root = CONFIGS[0].parent
    mink = load_config(root / "minkloc3d.yaml").train
    assert (mink.batch_size, mink.batch_size_limit, mink.lr, mink.weight_decay, mink.epochs,
            mink.milestones, mink.gamma) == (16, 256, 1e-3, 1e-3, 40, [30], 0.1)
    assert mink.batch_expansion_rate == 1.4 and mink.batch_expansion_threshold == 0.7
    pnv = load_config(root / "pointnetvlad.yaml").train
    assert (pnv.batch_size, pnv.lr, pnv.epochs) == (16, 1e-4, 80)


@pytest.mark.parametrize("patch, needle", [
    ({"train": {"epochs": 1, "lr": 1e-3, "lrr": 2}}, "unknown key 'train.lrr'"),
    ({"train": {"epochs": 0, "lr": 1e-3}}, "'train.epochs'"),
    ({"train": {"lr": 1e-3}}, "missing key 'train.epochs'"),
    ({"augmentation": {"flip_p": 0.9}}, "'augmentation.flip_p'"),
    ({"device": "tpu"}, "key 'device': unknown device 'tpu': use auto, cpu, cuda or cuda:N"),
    ({"device": "cuda:"}, "key 'device': unknown device"),
    ({"train": {"epochs": 1, "lr": 1e-3, "batch_size": 32, "batch_size_limit": 16}},
     "batch_size_limit"),
])
def test_bad_values_name_the_key_and_the_file(patch: dict, needle: str) -> None:
    with pytest.raises(ConfigError) as err:
        parse_config({**BASE, **patch}, "cfg.yaml")
    msg = str(err.value)
    assert needle in msg and msg.startswith("cfg.yaml: ") and "\n" not in msg


def test_unreadable_files(tmp_path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "none.yaml")
    (tmp_path / "bad.yaml").write_text("a: [1,\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(tmp_path / "bad.yaml")


@pytest.mark.parametrize("device", ["auto", "cpu", "cuda", "cuda:1"])
def test_every_device_spelling_is_accepted(device: str) -> None:
    """Whether the device exists is checked when training starts, not when the file is read."""
    assert parse_config({**BASE, "device": device}, "cfg.yaml").device == device

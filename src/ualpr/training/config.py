"""The training configuration: a YAML file validated by pydantic, errors on one line.

Unknown keys are refused (`extra='forbid'`), so a typo never silently falls back to a default.
The resolved configuration (CLI overrides applied) is saved as `RUN_DIR/config.yaml`; it is itself
a valid `--config`, and `load_trained_model` rebuilds the network from it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, model_validator

from ualpr.configfile import read_yaml, validate
from ualpr.devices import DeviceSpec


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class DataConfig(_Strict):
    """Which training set of the benchmark folder to train on."""

    training_set: str = Field(
        description="name -> DIR/training_queries_<name>.pickle, or a .pickle path relative to DIR"
    )
    root: str | None = Field(None, description="folder the tuples' paths start from (rel. to DIR)")
    cache: bool = True
    num_workers: int = Field(0, ge=0, le=256)


class ModelConfig(_Strict):
    name: str
    kwargs: dict[str, Any] = Field(default_factory=dict)


class OptimConfig(_Strict):
    epochs: int = Field(ge=1, le=100_000)
    batch_size: int = Field(16, ge=4, le=65536)
    batch_size_limit: int | None = Field(None, ge=4, le=65536,
                                         description="None: no batch expansion")
    batch_expansion_rate: float = Field(1.4, gt=1.0, le=100.0)
    batch_expansion_threshold: float = Field(0.7, ge=0.0, le=1.0)
    lr: float = Field(gt=0.0)
    weight_decay: float = Field(0.0, ge=0.0)
    milestones: list[int] = Field(default_factory=list)
    gamma: float = Field(0.1, gt=0.0)

    @model_validator(mode="after")
    def _check(self) -> OptimConfig:
        if self.batch_size_limit is not None and self.batch_size_limit < self.batch_size:
            raise ValueError("batch_size_limit must be >= batch_size")
        return self


class LossConfig(_Strict):
    name: Literal["batch_hard_triplet"] = "batch_hard_triplet"
    margin: float = Field(0.2, gt=0.0)
    swap: bool = True
    members: int = Field(1, ge=1, le=64, description="the descriptor holds this many members "
                         "side by side (a packed ensemble); each gets its own loss")


class AugmentationConfig(_Strict):
    enabled: bool = True
    jitter_sigma: float = Field(0.001, ge=0.0)
    jitter_clip: float = Field(0.002, ge=0.0)
    remove_points_max: float = Field(0.1, ge=0.0, lt=1.0)
    translation_sigma: float = Field(0.01, ge=0.0)
    block_removal_p: float = Field(0.4, ge=0.0, le=1.0)
    rotation_deg: float = Field(5.0, ge=0.0, le=180.0)
    sample_yaw_deg: float = Field(0.0, ge=0.0, le=180.0, description="a rotation about z per "
                                  "sample, uniform within +-this (180: full yaw)")
    flip_p: float = Field(0.25, ge=0.0, le=0.5)


class TrainConfig(_Strict):
    seed: int = Field(0, ge=0, lt=2 ** 63)
    device: DeviceSpec = Field("auto", description="auto, cpu, cuda or cuda:N")
    data: DataConfig
    model: ModelConfig
    train: OptimConfig
    loss: LossConfig = Field(default_factory=LossConfig)
    augmentation: AugmentationConfig = Field(default_factory=AugmentationConfig)
    keep_checkpoints: int | None = Field(
        3, ge=1, description="keep the last N epoch checkpoints; None keeps all"
    )
    tensorboard: bool = Field(False, description="also log to TensorBoard (needs the "
                                                 "`tensorboard` package; refused without it)")

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False)


def parse_config(data: Any, source: str = "<config>") -> TrainConfig:
    """Validate a mapping; a problem becomes one ConfigError naming `source` and the key."""
    return validate(TrainConfig, data, source)


def load_config(path: str | Path) -> TrainConfig:
    return parse_config(read_yaml(path), str(path))

"""The worlds configuration (`configs/worlds/*.yaml`), validated with one-line errors."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from ualpr.configfile import read_yaml, validate
from ualpr.data.synthetic.lidar import LidarConfig


class _Strict(BaseModel):
    # inf / nan are refused: `route_m: .inf` would make the route planner loop for ever. The
    # upper bounds below keep a typo (a kilometre for a metre) from asking for days of work.
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


def _ordered_range(v: tuple[float, float], low: float, high: float) -> tuple[float, float]:
    if not low <= v[0] <= v[1] <= high:
        raise ValueError(f"must be [low, high] with {low:g} <= low <= high <= {high:g}")
    return v


# Named sensors: `sensor: vlp16`, or `sensor: {preset: vlp16, range_noise_m: 0.03}` to change
# a field. Vertical fields of view and ranges from the makers' data sheets; columns per turn
# kept near 1024 so a scan costs about the same. The Avia's non-repetitive rosette is modelled
# as a uniform grid over its 70.4 x 77.2 degree view (what its 0.1 s integration covers).
SENSOR_PRESETS: dict[str, dict] = {
    "vlp16": {"beams": 16, "vfov_deg": (-15.0, 15.0), "max_range_m": 100.0,
              "range_noise_m": 0.03},                                  # Velodyne VLP-16
    "hdl32": {"beams": 32, "vfov_deg": (-30.67, 10.67), "max_range_m": 100.0,
              "range_noise_m": 0.02},                                  # Velodyne HDL-32E
    "os1-64": {},                                                      # Ouster OS1-64 (default)
    "os1-128": {"beams": 128, "vfov_deg": (-22.5, 22.5)},              # Ouster OS1-128
    "avia": {"beams": 80, "vfov_deg": (-38.6, 38.6), "hfov_deg": 70.4, "columns": 2048,
             "max_range_m": 190.0, "range_noise_m": 0.02},             # Livox Avia
}


class SensorSpec(_Strict):
    """The simulated lidar (see `lidar.LidarConfig`); defaults resemble a 64-beam Ouster.

    `preset` names one of `SENSOR_PRESETS`, whose values replace the defaults (fields given
    beside it win); a bare name stands for `{preset: name}`. `hfov_deg`: the horizontal field
    of view, centred on the forward axis (360 for a spinning lidar)."""

    preset: str | None = None
    beams: int = Field(64, ge=1, le=1024)
    vfov_deg: tuple[float, float] = (-22.5, 22.5)
    hfov_deg: float = Field(360.0, gt=0, le=360)
    columns: int = Field(1024, ge=8, le=16384)
    max_range_m: float = Field(120.0, gt=0, le=1000)
    min_range_m: float = Field(0.3, ge=0, le=100)
    mount_height_m: float = Field(1.9, gt=0, le=100)
    range_noise_m: float = Field(0.015, ge=0, le=10)
    dropout: float = Field(0.02, ge=0, le=1)
    dropout_far: float = Field(0.25, ge=0, le=1)

    @model_validator(mode="before")
    @classmethod
    def _from_preset(cls, data: object) -> object:
        if isinstance(data, str):
            data = {"preset": data}
        if isinstance(data, dict) and data.get("preset") is not None:
            name = data["preset"]
            if name not in SENSOR_PRESETS:
                raise ValueError(f"unknown sensor preset {name!r}: use one of "
                                 f"{', '.join(SENSOR_PRESETS)}")
            data = {**SENSOR_PRESETS[name], **data}
        return data

    def lidar_config(self) -> LidarConfig:
        """The simulated lidar this describes."""
        return LidarConfig(self.beams, tuple(self.vfov_deg), self.columns, self.max_range_m,
                           self.min_range_m, self.mount_height_m, self.range_noise_m,
                           self.dropout, self.dropout_far, self.hfov_deg)

    @field_validator("vfov_deg")
    @classmethod
    def _vfov(cls, v: tuple[float, float]) -> tuple[float, float]:
        return _ordered_range(v, -90.0, 90.0)


class SubmapSpec(_Strict):
    """How scans become submaps (see `preprocess.SubmapConfig`)."""

    crop_m: float = Field(25.0, gt=0, le=1000)
    min_range_m: float = Field(0.1, ge=0, le=100)
    max_range_m: float = Field(80.0, gt=0, le=1000)
    ground: Literal["ransac", "height"] = "ransac"
    ground_threshold_m: float = Field(0.2, gt=0, le=100)


class VariationSpec(_Strict):
    """How repeated drives of one place differ."""

    lane_offset_sd_m: float = Field(0.8, ge=0, le=100)
    lateral_noise_m: float = Field(0.3, ge=0, le=100)
    heading_noise_deg: float = Field(2.0, ge=0, le=180)
    tilt_deg: float = Field(0.6, ge=0, le=2.5)
    foliage_scale: tuple[float, float] = (0.55, 1.1)
    construction_per_km: float = Field(0.4, ge=0, le=1000)
    weather: dict[Literal["clear", "rain", "fog"], float] = {"clear": 0.6, "rain": 0.25,
                                                             "fog": 0.15}
    speed_mps: tuple[float, float] = (6.0, 10.0)

    @field_validator("foliage_scale")
    @classmethod
    def _foliage(cls, v: tuple[float, float]) -> tuple[float, float]:
        return _ordered_range(v, 0.0, 10.0)

    @field_validator("speed_mps")
    @classmethod
    def _speed(cls, v: tuple[float, float]) -> tuple[float, float]:
        return _ordered_range(v, 0.5, 100.0)  # timestamps are distances over speeds

    @field_validator("weather")
    @classmethod
    def _weights(cls, v: dict[str, float]) -> dict[str, float]:
        if any(w < 0 for w in v.values()):
            raise ValueError("weather weights must be >= 0")
        return v


class CrossRunSpec(_Strict):
    """Oxford-style repeated runs of one route; test regions held out from training."""

    runs: int = Field(5, ge=2, le=100)
    reverse_runs: int = Field(1, ge=0)
    route_m: float = Field(1200.0, gt=0, le=100_000)
    test_regions: int = Field(2, ge=1, le=100)
    test_region_m: float = Field(150.0, gt=0, le=10_000)
    buffer_m: float = Field(25.0, ge=0, le=10_000)
    train_spacing_m: float = Field(5.0, ge=0.5, le=1000)
    test_spacing_m: float = Field(10.0, ge=0.5, le=1000)
    positive_m: float = Field(25.0, gt=0, le=1000)
    train_positive_m: float = Field(10.0, gt=0, le=1000)
    train_non_negative_m: float = Field(50.0, gt=0, le=10_000)

    @field_validator("reverse_runs")
    @classmethod
    def _fewer_reversed(cls, v: int, info) -> int:  # noqa: ANN001
        runs = info.data.get("runs", 2)
        if v >= runs:
            raise ValueError(f"must be smaller than runs ({runs})")
        return v


class InSessionSpec(_Strict):
    """MulRan-style sequences that revisit earlier stretches after a time gap."""

    train_sequences: int = Field(2, ge=0, le=100)
    test_sequences: int = Field(1, ge=1, le=100)
    pattern: list[Literal["new", "revisit"]] = Field(
        ["new", "new", "revisit", "new", "revisit"], max_length=100)
    reverse_share: float = Field(0.5, ge=0, le=1, description="share of the revisit stretches "
                                 "driven in the opposite direction")
    segment_m: float = Field(600.0, gt=0, le=100_000)
    spacing_m: float = Field(4.0, ge=0.5, le=1000)
    train_positive_m: float = Field(10.0, gt=0, le=1000)
    train_non_negative_m: float = Field(20.0, gt=0, le=10_000)
    exclude_s: float = Field(90.0, ge=0, le=1e6)
    revisit_m: float = Field(10.0, gt=0, le=1000)

    @field_validator("pattern")
    @classmethod
    def _starts_new(cls, v: list[str]) -> list[str]:
        if not v or v[0] != "new":
            raise ValueError("must start with 'new' (there is nothing to revisit yet)")
        return v


class EnvironmentSpec(_Strict):
    name: str = Field(pattern=r"^[A-Za-z][A-Za-z0-9_-]*$")
    style: Literal["oldtown", "suburb", "campus", "riverside"]
    size_m: tuple[float, float] = (800.0, 800.0)
    cross_run: CrossRunSpec | None = CrossRunSpec()
    insession: InSessionSpec | None = None
    sensor: SensorSpec | None = Field(None, description="this environment's lidar; default: "
                                      "the config's `sensor`")

    @field_validator("size_m")
    @classmethod
    def _size(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not all(50.0 <= x <= 50_000.0 for x in v):
            raise ValueError("each side must be between 50 and 50000 m")
        return v


class WorldsConfig(_Strict):
    seed: int = Field(0, ge=0, lt=2 ** 63)
    sensor: SensorSpec = SensorSpec()
    submap: SubmapSpec = SubmapSpec()
    variation: VariationSpec = VariationSpec()
    environments: list[EnvironmentSpec] = Field(min_length=1, max_length=100)
    training_mixes: dict[str, list[str]] = Field(
        default_factory=dict, description="name -> training sets (an environment's cross-run "
        "set `<env>`, its in-session one `<env>_insession`) pooled into "
        "training_queries_<name>.pickle: one network trained on many styles and sensors")

    @model_validator(mode="after")
    def _mixes(self) -> WorldsConfig:
        available = {e.name for e in self.environments if e.cross_run is not None} | {
            f"{e.name}_insession" for e in self.environments
            if e.insession is not None and e.insession.train_sequences > 0}
        for name, parts in self.training_mixes.items():
            if not re.fullmatch(r"[A-Za-z][A-Za-z0-9_-]*", name) or name in available:
                raise ValueError(f"training_mixes: {name!r} must be a new name (letters, "
                                 "digits, _ and -)")
            unknown = [p for p in parts if p not in available]
            if not parts or unknown:
                raise ValueError(f"training_mixes.{name}: unknown training set(s) "
                                 f"{', '.join(map(repr, unknown)) or '(none given)'} "
                                 f"(available: {', '.join(sorted(available))})")
        return self

    def sensor_of(self, environment: str) -> SensorSpec:
        """The lidar that records `environment`: its own, else the config's."""
        spec = next(e for e in self.environments if e.name == environment)
        return spec.sensor or self.sensor

    @field_validator("environments")
    @classmethod
    def _unique_names(cls, v: list[EnvironmentSpec]) -> list[EnvironmentSpec]:
        names = [e.name for e in v]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"environment names must be unique, repeated: {', '.join(dup)}")
        return v


def parse_config(data: object, source: str = "<config>") -> WorldsConfig:
    """Validate a loaded YAML object; errors name the source and the offending key."""
    return validate(WorldsConfig, data, source)


def load_config(path: str | Path) -> WorldsConfig:
    return parse_config(read_yaml(path), str(path))

"""The benchmark configuration (`configs/benchmark/*.yaml`), validated before any work starts.

Paths inside the file are relative to the file itself, so a config and the configs it names
travel together. Unknown keys, missing files, unknown methods and unknown sets are one-line
errors naming the key or the file.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from ualpr.configfile import apply_overrides, read_yaml, validate
from ualpr.devices import DeviceSpec
from ualpr.errors import ConfigError
from ualpr.evaluation.bootstrap import BootstrapOptions
from ualpr.evaluation.protocols import ProtocolOptions


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class DataSection(_Strict):
    """Where the benchmark folder comes from: generated worlds, or an existing folder."""

    worlds: str | None = Field(None, description="worlds config, generated into OUT/data")
    root: str | None = Field(None, description="an existing benchmark folder or dataset root")
    extra: list[str] = Field(default_factory=list, description="more folders of evaluation "
                             "sets, tested beside the main data's: real recordings that "
                             "`ualpr prepare` made, say, next to generated worlds")

    @model_validator(mode="after")
    def _one(self) -> DataSection:
        if (self.worlds is None) == (self.root is None):
            raise ValueError("give exactly one of data.worlds or data.root")
        return self


class ProtocolSection(_Strict):
    """One test set's protocol settings where they differ from the paper's (`ualpr evaluate`'s
    flags): short real recordings need a shorter in-session exclusion window than 90 s."""

    exclude_seconds: float = Field(90.0, ge=0, description="in-session exclusion window")
    revisit_m: float | None = Field(None, gt=0, description="in-session revisit radius "
                                    "(default: the set's, else the paper's 10 m)")
    boundary: Literal["paper", "released"] = "paper"
    positive_m: float | None = Field(None, gt=0, description="cross-run positives radius "
                                     "(default: the set's positives and radius)")
    block_s: float | None = Field(None, gt=0, description="in-session resampling blocks of "
                                  "this set, seconds (default: intervals.block_s)")
    reason: str = Field("", description="why this set's protocol differs (required with "
                        "block_s: a shorter block makes more, more correlated units)")

    @model_validator(mode="after")
    def _block_needs_a_reason(self) -> ProtocolSection:
        if self.block_s is not None and not self.reason.strip():
            raise ValueError("block_s needs a reason: say why this set resamples in blocks "
                             "other than the benchmark's")
        return self

    def options(self) -> ProtocolOptions:
        return ProtocolOptions(exclude_seconds=self.exclude_seconds, revisit_m=self.revisit_m,
                               boundary=self.boundary, positive_m=self.positive_m)


class MethodEntry(_Strict):
    """One method of the benchmark: its config (name defaults) and overrides."""

    config: str | None = Field(None, description="method YAML; default: the method's defaults")
    options: dict[str, Any] = Field(default_factory=dict)
    train: dict[str, Any] = Field(default_factory=dict)


class AblationSection(_Strict):
    ensemble_sizes: list[int] = Field(default_factory=list, description="M values to evaluate")


class ArchitecturesSection(_Strict):
    """Standard vs Ensembles for several networks (the paper's Figure 4)."""

    networks: dict[str, str] = Field(min_length=1, description="name -> training config")
    train_on: list[str] = Field(default_factory=list, description="default: the benchmark's")


class DeploySection(_Strict):
    """A network for loop closure on a robot, trained beside the benchmark's (not a row of its
    tables): Standard on `train_on` with `network`, e.g. sensor-frame drives and a full turn per
    sample, so that at run time it needs no heading (docs/localization.md)."""

    network: str = Field(description="training config (configs/train/)")
    train_on: str = Field(description="its training set (training_queries_*)")


class VerifySection(_Strict):
    """Rows `<method>+verify`: these methods' candidates verified geometrically on the test
    sets' own submaps (`ualpr.evaluation.verified`), beside their unverified rows."""

    methods: list[str] = Field(min_length=1, description="methods of `methods:` to verify")
    config: str = Field("default", description="configs/verify config (name or path)")
    k: int = Field(10, ge=1, le=100, description="candidates of each method verified")


class RuntimeSection(_Strict):
    """Table III, timed on the benchmark's `device` (`ualpr.methods.runtime`): the median and
    interquartile range of `queries` x `rounds` queries per method (the defaults are those of
    `ualpr runtime`)."""

    enabled: bool = True
    database: int = Field(1000, ge=1, le=10_000_000)
    queries: int = Field(50, ge=1, le=100_000)
    rounds: int = Field(5, ge=1, le=1000)


class IntervalsSection(_Strict):
    """The paired bootstrap of every table cell (`ualpr.evaluation.bootstrap`)."""

    resamples: int = Field(1000, ge=0, description="0: no intervals")
    seed: int = Field(0, description="seed of the resamples (not of training)")
    block_s: float = Field(30.0, gt=0, description="in-session resampling blocks, seconds")
    level: float = Field(0.95, gt=0, lt=1)

    def options(self) -> BootstrapOptions:
        return BootstrapOptions(self.resamples, self.seed, self.block_s, self.level)


class BenchmarkConfig(_Strict):
    name: str
    description: str = ""
    seed: int = Field(0, ge=0, lt=2 ** 63)
    device: DeviceSpec = Field("auto", description="auto, cpu, cuda or cuda:N")
    data: DataSection
    network: str = Field(description="training config of the base network (configs/train/)")
    train_on: list[str] = Field(min_length=1, description="training sets (training_queries_*)")
    test_on: list[str] = Field(min_length=1, description="evaluation sets")
    environments: dict[str, str] = Field(
        default_factory=dict, description="set name -> environment, for novel-environment marks")
    protocols: dict[str, ProtocolSection] = Field(
        default_factory=dict, description="set name -> its protocol settings (default: the "
                                          "paper's)")
    methods: dict[str, MethodEntry] = Field(min_length=1)
    ablation: AblationSection = Field(default_factory=AblationSection)
    architectures: ArchitecturesSection | None = None
    deploy: DeploySection | None = None
    verify: VerifySection | None = None
    runtime: RuntimeSection = Field(default_factory=RuntimeSection)
    intervals: IntervalsSection = Field(default_factory=IntervalsSection)
    workers: int = Field(2, ge=1, le=256, description="processes for world generation")

    # Set by `load_benchmark_config`: the folder relative paths start from.
    base_dir: Path = Field(Path("."), exclude=True)

    def path(self, value: str) -> Path:
        p = Path(value).expanduser()
        return p if p.is_absolute() else (self.base_dir / p).resolve()

    def protocol(self, test_set: str) -> ProtocolOptions:
        """The protocol settings of `test_set`: its `protocols` entry, else the paper's."""
        entry = self.protocols.get(test_set)
        return entry.options() if entry is not None else ProtocolOptions()

    def verify_options(self) -> Any:
        """The `VerifyOptions` of `verify.config`: a shipped name, or a path relative to the
        config file."""
        from ualpr.verification import load_verify_options

        value = self.verify.config if self.verify is not None else "default"
        named = "/" not in value and not value.endswith((".yaml", ".yml"))
        return load_verify_options(value if named else self.path(value))

    def bootstrap(self, test_set: str) -> BootstrapOptions:
        """The intervals of `test_set`: the benchmark's, with the set's own block length where
        its `protocols` entry gives one."""
        entry = self.protocols.get(test_set)
        options = self.intervals.options()
        if entry is not None and entry.block_s is not None:
            options = dataclasses.replace(options, block_s=entry.block_s)
        return options


def method_sections(cfg: BenchmarkConfig, name: str) -> tuple[dict, dict]:
    """The (options, train) of a method: its config file's sections, then the overrides."""
    from ualpr.methods import load_method_config

    entry = cfg.methods[name]
    base = load_method_config(cfg.path(entry.config) if entry.config else name)
    return {**base.options, **entry.options}, {**base.train, **entry.train}


def check_method_sections(cfg: BenchmarkConfig, name: str, where: str) -> None:
    """A method's options and train options parsed now, so a typo in the last method is refused
    before the first one trains for an hour."""
    from ualpr.methods.base import method_class, parse_options

    cls = method_class(name)
    options, train = method_sections(cfg, name)
    parse_options(cls.Options, options, f"{where}.options")
    parse_options(cls.TrainOptions, train, f"{where}.train")


def load_benchmark_config(path: str | Path,
                          overrides: Sequence[tuple[str, Any]] = ()) -> BenchmarkConfig:
    """Read and validate; check that every file it names exists and every method is known.

    `overrides` are `(dotted.key, value)` pairs set into the file's mapping before validation
    (`ualpr benchmark --set`), so an unknown key is refused as one in the file would be; a
    relative path they give is, like the file's, relative to the file."""
    from ualpr.methods import load_method_config, method_class, method_with_role

    path = Path(path)
    source = str(path)
    if overrides:
        source = f"{path} with --set {', '.join(key for key, _ in overrides)}"
    raw = apply_overrides(read_yaml(path, "benchmark config"), overrides, source)
    if isinstance(raw, dict) and "base_dir" in raw:
        raise ConfigError(f"{source}: unknown key 'base_dir'")
    cfg = validate(BenchmarkConfig, raw, source, base_dir=path.resolve().parent)

    def must_exist(value: str, key: str) -> None:
        if not cfg.path(value).exists():
            raise ConfigError(f"{path}: {key}: {cfg.path(value)} does not exist")

    must_exist(cfg.network, "network")
    for name, entry in cfg.methods.items():
        if entry.config is not None:  # first: it may name the file of a method of one's own
            must_exist(entry.config, f"methods.{name}.config")
            if load_method_config(cfg.path(entry.config)).name != name:
                raise ConfigError(f"{path}: methods.{name}.config names another method")
        try:
            method_class(name)
        except ConfigError as exc:
            raise ConfigError(f"{path}: methods: {exc}") from None
        check_method_sections(cfg, name, f"{path}: methods.{name}")
    if cfg.architectures is not None:
        if method_with_role(list(cfg.methods), "reference") is None:
            raise ConfigError(f"{path}: architectures: needs a reference ensemble (role "
                              "'reference', e.g. ensemble) in methods")
        for name, value in cfg.architectures.networks.items():
            must_exist(value, f"architectures.networks.{name}")
    if cfg.deploy is not None:
        must_exist(cfg.deploy.network, "deploy.network")
    if cfg.verify is not None:
        for name in cfg.verify.methods:
            if name not in cfg.methods:
                raise ConfigError(f"{path}: verify.methods: {name!r} is not one of methods")
        cfg.verify_options()
    if cfg.data.worlds is not None:
        must_exist(cfg.data.worlds, "data.worlds")
    if cfg.data.root is not None and not cfg.path(cfg.data.root).is_dir():
        raise ConfigError(f"{path}: data.root: dataset root {cfg.path(cfg.data.root)} "
                          "is not a folder")
    for k, extra in enumerate(cfg.data.extra):
        if not cfg.path(extra).is_dir():
            raise ConfigError(f"{path}: data.extra.{k}: {cfg.path(extra)} is not a folder (make "
                              "one with `ualpr prepare`)")
    for name in cfg.protocols:
        if name not in cfg.test_on:
            raise ConfigError(f"{path}: protocols.{name}: not a set of test_on")
    for m in cfg.ablation.ensemble_sizes:
        if m < 1:
            raise ConfigError(f"{path}: ablation.ensemble_sizes: sizes must be >= 1, got {m}")
    return cfg

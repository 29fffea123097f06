"""Uncertainty methods: one file each, one interface (`base.Method`), found by name.

`method_class("ppe")` finds a method; `load_method_config(spec)` reads `configs/methods/*.yaml`
(or takes a bare name, meaning the paper's defaults), whose sections are:

    method: ppe          # the registered name
    options: {...}       # test-time options (Method.Options)
    train: {...}         # what `ualpr train --method` uses (the method's train options)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ualpr.configfile import read_yaml
from ualpr.errors import ConfigError
from ualpr.methods.base import Method, TrainRequest, method_class, method_names, parse_options

__all__ = ["Method", "MethodConfig", "TrainRequest", "load_method_config", "method_class",
           "method_names", "method_with_role"]


@dataclass
class MethodConfig:
    """A method's name and its `options:` and `train:` sections."""

    name: str
    options: dict[str, Any] = field(default_factory=dict)
    train: dict[str, Any] = field(default_factory=dict)
    source: str = "<defaults>"

    @property
    def cls(self) -> type[Method]:
        return method_class(self.name)


def method_with_role(names: Sequence[str], role: str) -> str | None:
    """The first of `names` whose method declares `role` ("baseline", "reference"), or None."""
    return next((n for n in names if method_class(n).role == role), None)


def load_method_config(spec: str | Path) -> MethodConfig:
    """A method config from a YAML file, or the defaults of the method called `spec`."""
    path = Path(spec)
    if path.suffix not in (".yaml", ".yml"):
        method_class(str(spec))  # an unknown name fails here, naming the known ones
        return MethodConfig(str(spec))
    raw = read_yaml(path, "method config") or {}
    if not isinstance(raw, dict) or "method" not in raw:
        raise ConfigError(f"{path}: a method config is a mapping with a `method:` name")
    unknown = sorted(set(map(str, raw)) - {"method", "options", "train", "description"})
    if unknown:
        raise ConfigError(f"{path}: unknown section(s) {', '.join(unknown)} "
                          "(known: method, options, train, description)")
    for key in ("options", "train"):
        if raw.get(key) is not None and not isinstance(raw[key], dict):
            raise ConfigError(f"{path}: `{key}:` must be a mapping")
    name = str(raw["method"])
    try:
        cls = method_class(name)
    except ConfigError as exc:
        raise ConfigError(f"{path}: method: {exc}") from None
    config = MethodConfig(name, dict(raw.get("options") or {}), dict(raw.get("train") or {}),
                          str(path))
    parse_options(cls.Options, config.options, f"{path}: options")  # typos fail here, early
    parse_options(cls.TrainOptions, config.train, f"{path}: train")
    return config

"""Uncertainty methods: one file each, one interface (`base.Method`), found by name.

`method_class("ppe")` finds a method; `load_method_config(spec)` reads `configs/methods/*.yaml`
(or takes a bare name, meaning the paper's defaults), whose sections are:

    method: ppe          # the registered name
    module: my_method.py # optional: a method of your own, one file beside the config
    options: {...}       # test-time options (Method.Options)
    train: {...}         # what `ualpr train --method` uses (the method's train options)

A method outside this package is one file defining a `Method` subclass with a `name` (it
registers itself when the file is imported) and one config whose `module:` names the file.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ualpr.configfile import read_yaml
from ualpr.errors import ConfigError
from ualpr.methods.base import (
    VERIFIED,
    Method,
    TrainRequest,
    display_name,
    method_class,
    method_names,
    parse_options,
)

__all__ = ["VERIFIED", "Method", "MethodConfig", "TrainRequest", "display_name",
           "load_method_config", "method_class", "method_names", "method_with_role"]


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


def import_method_file(file: Path, config: Path) -> None:
    """Import a method file named by a method config (its class registers itself). The file
    is the user's own code, run as a plugin: configs name it, nothing else loads code."""
    import importlib.util
    import sys
    import zlib

    file = file.resolve()
    if file.suffix != ".py" or not file.is_file():
        raise ConfigError(f"{config}: module: {file} is not a Python file")
    name = f"ualpr_method_{file.stem}_{zlib.crc32(str(file).encode()):08x}"
    if name in sys.modules:
        return
    spec = importlib.util.spec_from_file_location(name, file)
    if spec is None or spec.loader is None:
        raise ConfigError(f"{config}: module: cannot import {file}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except Exception as exc:  # noqa: BLE001 - the user's file: report it on one line
        del sys.modules[name]
        raise ConfigError(f"{config}: module: {file} failed to import: "
                          f"{type(exc).__name__}: {exc}") from None


def load_method_config(spec: str | Path) -> MethodConfig:
    """A method config from a YAML file, or the defaults of the method called `spec`."""
    path = Path(spec)
    if path.suffix not in (".yaml", ".yml"):
        method_class(str(spec))  # an unknown name fails here, naming the known ones
        return MethodConfig(str(spec))
    raw = read_yaml(path, "method config") or {}
    if not isinstance(raw, dict) or "method" not in raw:
        raise ConfigError(f"{path}: a method config is a mapping with a `method:` name")
    unknown = sorted(set(map(str, raw)) - {"method", "module", "options", "train",
                                            "description"})
    if unknown:
        raise ConfigError(f"{path}: unknown section(s) {', '.join(unknown)} "
                          "(known: method, module, options, train, description)")
    if raw.get("module") is not None:
        import_method_file(path.parent / str(raw["module"]), path)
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

"""Reading YAML configs into pydantic models, with every problem on one line naming the key.

Shared by the worlds, training and benchmark configs so they fail the same way: unknown keys are
refused (a typo never silently falls back to a default), and the message names the file. The
shipped configs live in the package (`ualpr/configs/<kind>/<name>.yaml`), so a command finds
`--config demo` from any folder and in a non-editable install (`shipped_config`).
"""

from __future__ import annotations

import copy
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel, ValidationError

from ualpr.errors import ConfigError, DataFormatError
from ualpr.fileio import MAX_CONFIG_BYTES, read_text_checked

Model = TypeVar("Model", bound=BaseModel)
SHIPPED_CONFIGS = Path(__file__).resolve().parent / "configs"  # the repository's configs/ -> here
MAX_DEPTH = 32  # mappings and lists within each other; real configs nest 4 deep
MAX_NODES = 1_000_000  # values, counting every use of a YAML alias (a "billion laughs" file)


def shipped_names(kind: str) -> list[str]:
    """The names of the shipped configs of `kind` (benchmark, train, worlds, methods)."""
    return sorted(p.stem for p in (SHIPPED_CONFIGS / kind).glob("*.yaml"))


def shipped_config(value: str | Path, kind: str) -> Path:
    """`value` as a path, unless it is a bare name (no path separator, no .yaml / .yml): then the
    shipped config `ualpr/configs/<kind>/<value>.yaml`, whatever the working folder. An unknown
    name is one ConfigError listing the names there are."""
    text = str(value)
    seps = {"/", os.sep, os.altsep} - {None}
    if any(s in text for s in seps) or text.lower().endswith((".yaml", ".yml")):
        return Path(value)
    names = shipped_names(kind)
    if text not in names:
        raise ConfigError(f"no shipped {kind} config named {text!r} (shipped: "
                          f"{', '.join(names) or 'none'}; or give the path of a YAML file)")
    return SHIPPED_CONFIGS / kind / f"{text}.yaml"


def read_yaml(path: str | Path, what: str = "config file") -> Any:
    """A YAML file's data: UTF-8, at most 16 MiB, nested at most 32 deep and of at most a
    million values once aliases are expanded; anything else is one ConfigError naming the file."""
    path = Path(path)
    try:
        text = read_text_checked(path, what, MAX_CONFIG_BYTES)
    except DataFormatError as exc:
        raise ConfigError(str(exc)) from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {_first_line(exc)}") from None
    except (ValueError, TypeError, OverflowError, RecursionError, MemoryError) as exc:
        # PyYAML's constructors raise these for e.g. `2020-13-45` (a date) or deep nesting
        raise ConfigError(f"{path}: not valid YAML ({type(exc).__name__}: "
                          f"{_first_line(exc)})") from None
    check_structure(data, str(path))
    return data


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return (text.splitlines()[0] if text else type(exc).__name__)[:200]


def check_structure(data: Any, source: str) -> None:
    """Refuse data nested deeper than MAX_DEPTH or of more than MAX_NODES values (aliases
    counted at every use), before anything walks it recursively."""
    todo = [(data, 0)]
    nodes = 0
    while todo:
        item, depth = todo.pop()
        nodes += 1
        if nodes > MAX_NODES:
            raise ConfigError(f"{source}: more than {MAX_NODES} values (aliases expanded)")
        if depth > MAX_DEPTH:
            raise ConfigError(f"{source}: nested more than {MAX_DEPTH} levels deep")
        if isinstance(item, dict):
            todo.extend((v, depth + 1) for kv in item.items() for v in kv)
        elif isinstance(item, (list, tuple, set)):
            todo.extend((v, depth + 1) for v in item)


def first_error(exc: ValidationError) -> str:
    """The first validation error as 'unknown key ...', 'missing key ...' or 'KEY: message'."""
    err = exc.errors()[0]
    loc = [str(p) for p in err["loc"]]
    where = ".".join(loc) or "(top level)"
    if err["type"] == "extra_forbidden":
        return f"unknown key {where!r}"
    if err["type"] == "missing":
        return f"missing key {where!r}"
    return f"key {where!r}: {err['msg']}"


def validate(model: type[Model], data: Any, source: str, **extra: Any) -> Model:
    """`model` from a loaded YAML mapping (plus `extra` fields); one ConfigError on failure."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping at the top level")
    try:
        return model.model_validate({**data, **extra})
    except ValidationError as exc:
        more = f" (and {exc.error_count() - 1} more)" if exc.error_count() > 1 else ""
        raise ConfigError(f"{source}: {first_error(exc)}{more}") from None


def apply_overrides(data: Any, overrides: Sequence[tuple[str, Any]], source: str) -> Any:
    """A copy of a loaded YAML mapping with each `(dotted.key, value)` set (`--set`), so a run can
    change a config without editing it. Missing mappings on the way are created: whether a key
    exists is for the config's own validation to say, which names an unknown one."""
    if not overrides:
        return data
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping at the top level")
    data = copy.deepcopy(data)
    for key, value in overrides:
        node = data
        parts = key.split(".")
        for i, part in enumerate(parts[:-1]):
            child = node.setdefault(part, {})
            if child is None:
                child = node[part] = {}
            if not isinstance(child, dict):
                where = ".".join(parts[: i + 1])
                raise ConfigError(f"{source}: --set {key}: {where!r} is not a mapping")
            node = child
        node[parts[-1]] = value
    check_structure(data, source)
    return data

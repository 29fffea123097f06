"""Reading YAML configs into pydantic models, with every problem on one line naming the key.

Shared by the worlds, training and benchmark configs so they fail the same way: unknown keys are
refused (a typo never silently falls back to a default), and the message names the file.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel, ValidationError

from ualpr.errors import ConfigError

Model = TypeVar("Model", bound=BaseModel)


def read_yaml(path: str | Path, what: str = "config file") -> Any:
    path = Path(path)
    try:
        return yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: {what} not found") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {str(exc).splitlines()[0]}") from None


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

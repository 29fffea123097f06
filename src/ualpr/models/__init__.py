"""Networks that turn a point cloud into a place descriptor.

Every model is an `nn.Module` whose `forward(clouds)` takes a float tensor (B, N, 3) of clouds on
the PointNetVLAD scale ([-1, 1]) and returns descriptors (B, D). `build_model` finds a model by
name, importing its module only when asked, so optional parts stay optional.
"""

from __future__ import annotations

import importlib
from typing import Any

from torch import nn

from ualpr.errors import ConfigError

MODELS: dict[str, str] = {
    "minkloc3d": "ualpr.models.minkloc3d:MinkLoc3D",
    "pointnetvlad": "ualpr.models.pointnetvlad:PointNetVLAD",
    "transloc3d": "ualpr.models.transloc3d:TransLoc3D",
}


def build_model(name: str, **kwargs: Any) -> nn.Module:
    """Instantiate model `name` with its keyword arguments (from a config's `model:` section)."""
    try:
        target = MODELS[name]
    except KeyError:
        raise ConfigError(f"unknown model {name!r} (known: {', '.join(sorted(MODELS))})") from None
    module_name, cls_name = target.split(":")
    cls = getattr(importlib.import_module(module_name), cls_name)
    try:
        return cls(**kwargs)
    except (TypeError, ValueError, RuntimeError, IndexError, ZeroDivisionError,
            OverflowError) as exc:  # a kwarg of the wrong type or size, from a config
        detail = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else ""
        raise ConfigError(f"model {name!r}: bad kwargs ({detail or type(exc).__name__})"
                          ) from None

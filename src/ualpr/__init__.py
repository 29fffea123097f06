"""ualpr: uncertainty-aware lidar place recognition, toolkit and benchmark."""

from __future__ import annotations

from typing import Any

__version__ = "0.1.0"

# Imported on first use, so that `import ualpr` (and every CLI start) stays cheap: torch and
# the networks load only when a localiser is asked for.
_LAZY = {"Localizer": "ualpr.localize", "Localization": "ualpr.localize"}
__all__ = ["Localization", "Localizer", "__version__"]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'ualpr' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))

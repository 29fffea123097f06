"""`ualpr train --method NAME`: train whatever a method needs, through the method's own class.

Standard, MC Dropout and ensemble members go through the standard trainer (a dropout rate or a
seed changed); PPE and STUN start from a trained standard run (`--teacher`). Which is which is
the method class's business (`Method.train_runs`), so this module has no per-method branches.
"""

from __future__ import annotations

from pathlib import Path

from ualpr.fileio import remove_stale_temps
from ualpr.methods import load_method_config
from ualpr.methods.base import TrainRequest
from ualpr.reproducibility import prepare_cpu_math


def train_method(spec: str | Path, request: TrainRequest) -> list[Path]:
    """Train method `spec` (a name or a method YAML); return the run folder(s) written."""
    prepare_cpu_math()
    config = load_method_config(spec)
    remove_stale_temps(request.out)  # what a killed run was writing when it died
    if not request.method_train:
        request.method_train = config.train
    return config.cls.train_runs(request)

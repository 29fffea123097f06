"""Atomic writes give the final file the mode the umask asks for, whoever created the temporary
(safetensors creates its files 0600), so results can be shared like any other file."""

from __future__ import annotations

import json
import os
import stat
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from ualpr.fileio import atomic_path, file_mode, write_text_atomic


@pytest.fixture
def umask_022() -> Iterator[None]:
    old = os.umask(0o022)
    try:
        yield
    finally:
        os.umask(old)


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_json_and_safetensors_end_up_0644_under_umask_022(tmp_path: Path, umask_022: None
                                                          ) -> None:
    from safetensors.numpy import save_file

    assert file_mode() == 0o644
    write_text_atomic(tmp_path / "metrics.json", json.dumps({"a": 1}))
    with atomic_path(tmp_path / "weights.safetensors") as tmp:
        save_file({"w": np.zeros(3, np.float32)}, str(tmp))
    assert _mode(tmp_path / "metrics.json") == 0o644
    assert _mode(tmp_path / "weights.safetensors") == 0o644


def test_checkpoint_weights_follow_the_umask(tmp_path: Path, umask_022: None) -> None:
    import torch

    from ualpr.training.checkpoints import save_state, save_weights

    save_weights(tmp_path / "model.safetensors", torch.nn.Linear(2, 2))
    save_state(tmp_path / "state", {"step": 1, "w": torch.zeros(2)})
    for name in ("model.safetensors", "state.safetensors", "state.json"):
        assert _mode(tmp_path / name) == 0o644, name


def test_a_stricter_umask_is_followed_too(tmp_path: Path) -> None:
    old = os.umask(0o077)
    try:
        write_text_atomic(tmp_path / "private.json", "{}")
    finally:
        os.umask(old)
    assert _mode(tmp_path / "private.json") == 0o600

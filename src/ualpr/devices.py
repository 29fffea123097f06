"""One device option for everything that runs a network: `auto`, `cpu`, `cuda` or `cuda:N`.

`check_device` validates the spelling alone (argparse and config files call it, so a typo is
refused before any work); `resolve_device` also checks that the device exists here and returns
the `torch.device` to use. Both fail with one line naming what is wrong.
"""

from __future__ import annotations

import re
from typing import Annotated

import torch
from pydantic import AfterValidator
from pydantic_core import PydanticCustomError

from ualpr.errors import ConfigError

DEVICE_CHOICES = "auto, cpu, cuda or cuda:N"
_SPELLING = re.compile(r"^(auto|cpu|cuda(:(0|[1-9][0-9]{0,3}))?)$")


def check_device(spec: str) -> str:
    """`spec` if it spells a device (auto, cpu, cuda, cuda:N), else a one-line ConfigError."""
    text = str(spec).strip()
    if not _SPELLING.match(text):
        raise ConfigError(f"unknown device {spec!r}: use {DEVICE_CHOICES}")
    return text


def _config_device(value: str) -> str:
    try:
        return check_device(value)
    except ConfigError as exc:
        raise PydanticCustomError("device", str(exc)) from None


# The `device:` field of a config file: any spelling `check_device` accepts, refused on the
# config's one line ("FILE: key 'device': unknown device ...") otherwise.
DeviceSpec = Annotated[str, AfterValidator(_config_device)]


def resolve_device(spec: str | torch.device = "auto", local_rank: int = 0) -> torch.device:
    """The torch device `spec` names on this machine.

    `auto` is CUDA when a GPU is present (the process's `local_rank`-th of them under torchrun),
    otherwise the CPU; `cuda` is likewise the `local_rank`-th GPU; `cuda:N` must exist.
    """
    if isinstance(spec, torch.device):
        spec = str(spec)
    text = check_device(spec)
    if text == "cpu" or (text == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise ConfigError(f"device {text!r} asked for, but no CUDA device is available here "
                          "(use --device cpu or auto)")
    count = torch.cuda.device_count()
    if text in ("auto", "cuda"):
        return torch.device("cuda", local_rank % count)
    index = int(text.split(":")[1])
    if index >= count:
        raise ConfigError(f"device {text!r} asked for, but this machine has {count} CUDA "
                          f"device(s): cuda:0..cuda:{count - 1}")
    return torch.device("cuda", index)


def synchronize(device: torch.device) -> None:
    """Wait for queued kernels, so a timer around GPU work measures the work (no-op on CPU)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)

"""Checked option types shared by the sub-commands: a bad value is refused by argparse, on one
line naming the option, before any work (`nan`, `inf`, negative sizes and seeds never get in)."""

from __future__ import annotations

import argparse
import math


def _number(text: str, kind: type) -> float:
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


def count(text: str) -> int:
    """An integer >= 1 (a size, a number of workers, rounds, queries, ...)."""
    value = int(_number(text, int))
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: must be at least 1")
    return value


def index(text: str) -> int:
    """An integer >= 0 (an ensemble member)."""
    value = int(_number(text, int))
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: must be at least 0")
    return value


def seed(text: str) -> int:
    """A random seed: an integer in [0, 2**63)."""
    value = int(_number(text, int))
    if not 0 <= value < 1 << 63:
        raise argparse.ArgumentTypeError(f"{text!r}: a seed is an integer in [0, 2**63)")
    return value


def non_negative(text: str) -> float:
    """A finite number >= 0."""
    value = _number(text, float)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: must be >= 0")
    return value


def positive(text: str) -> float:
    """A finite number > 0."""
    value = _number(text, float)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"{text!r}: must be > 0")
    return value


def probability(text: str) -> float:
    """A finite number strictly between 0 and 1."""
    value = _number(text, float)
    if not 0 < value < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: must be strictly between 0 and 1")
    return value


def device(text: str) -> str:
    """A device to run networks on: auto, cpu, cuda or cuda:N (`ualpr.devices`; whether it
    exists here is checked when it is resolved, before any work)."""
    from ualpr.devices import check_device
    from ualpr.errors import ConfigError

    try:
        return check_device(text)
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_device_option(parser: argparse.ArgumentParser, default: str | None = "auto",
                      what: str = "the networks") -> None:
    """The one `--device` option of every command that runs a network."""
    shown = "the config's" if default is None else default
    parser.add_argument("--device", type=device, default=default, metavar="DEVICE",
                        help=f"where {what} run: auto (CUDA when present), cpu, cuda or cuda:N "
                             f"(default: {shown})")

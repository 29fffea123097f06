"""What the sub-commands share: checked option types, so a bad value is refused by argparse on
one line naming the option before any work (`nan`, `inf`, negative sizes and seeds never get in);
the one spelling of the common options (`--quiet`, `--device`, `--config NAME|FILE`); and the
help layout (every default shown, examples at the end)."""

from __future__ import annotations

import argparse
import contextlib
import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

DEFAULT = "default:"  # the one way a help states a default: "(default: X)"


class HelpFormatter(argparse.HelpFormatter):
    """Every option's default at the end of its help, in one form, `(default: X)`, and the
    examples kept as written.

    The default is added unless the help already states one in that form (an option whose
    default is None says what None means: "(default: the config's)"), or the option is a flag;
    a description or epilog with line breaks (the examples, usage forms) is printed as laid out,
    a one-line one is wrapped."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        if (DEFAULT in text or not action.option_strings or action.default is None
                or action.default is argparse.SUPPRESS or action.nargs == 0):
            return action.help
        return f"{text} ({DEFAULT} %(default)s)"

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        if "\n" in text:
            return "".join(indent + line for line in text.splitlines(keepends=True))
        return super()._fill_text(text, width, indent)


def examples(*lines: str) -> str:
    """An epilog of example command lines, each shown as written."""
    return "examples:\n" + "\n".join(f"  {line}" for line in lines)


def add_quiet_option(parser: argparse.ArgumentParser, what: str = "progress bars") -> None:
    """The one `-q/--quiet` of every command; `--no-progress`, the old spelling of `generate`
    and `train`, stays as a hidden alias so existing scripts keep working."""
    parser.add_argument("-q", "--quiet", action="store_true", help=f"no {what}")
    parser.add_argument("--no-progress", dest="quiet", action="store_true",
                        help=argparse.SUPPRESS)


def add_out_option(parser: argparse.ArgumentParser, help: str, *, metavar: str = "DIR",
                   required: bool = True, **kwargs: Any) -> None:
    """The one `-o/--out` of every command that writes a folder."""
    parser.add_argument("-o", "--out", required=required, type=Path, metavar=metavar,
                        help=help, **kwargs)


def config_file(kind: str) -> Callable[[str], Path]:
    """An option type for `--config`: a YAML path, or the bare name of a shipped config of
    `kind` (`demo` for `ualpr/configs/benchmark/demo.yaml`), found from any folder."""

    def convert(text: str) -> Path:
        from ualpr.configfile import shipped_config
        from ualpr.errors import ConfigError

        try:
            return shipped_config(text, kind)
        except ConfigError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    return convert


def key_value(text: str) -> tuple[str, Any]:
    """`KEY=VALUE` of `--set`: a dotted key into a config's mapping and a YAML value (`50`,
    `cpu`, `1.0e-3`, `[a, b]`, `null`)."""
    import yaml

    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or not key or any(not part for part in key.split(".")):
        raise argparse.ArgumentTypeError(f"{text!r}: expected KEY=VALUE with a dotted KEY, "
                                         "e.g. runtime.queries=50")
    try:
        parsed = yaml.safe_load(value) if value.strip() else None
    except (yaml.YAMLError, ValueError, TypeError, OverflowError, RecursionError) as exc:
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:200]
        raise argparse.ArgumentTypeError(f"{text!r}: the value is not YAML ({first})") from None
    return key, parsed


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


def output_held(out: Path, command: str) -> contextlib.AbstractContextManager:
    """`ualpr.fileio.output_lock` on `--out` for `command`; under torchrun only rank 0 takes it
    (every rank of one training writes the same run folder)."""
    from ualpr.fileio import output_lock

    if os.environ.get("RANK", "0") != "0":
        return contextlib.nullcontext(out)
    return output_lock(out, command)

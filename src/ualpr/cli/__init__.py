"""The `ualpr` command. Each sub-command lives in its own module and registers itself here.

A sub-command module defines `register(subparsers)`, which adds its parser and sets
`func=handler`; the handler takes the parsed arguments and returns an exit code (or None for 0).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from ualpr import __version__
from ualpr.errors import UalprError

_COMMANDS = ("generate", "prepare", "train", "evaluate", "benchmark", "runtime", "calibrate",
             "combine")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ualpr",
        description="Uncertainty-aware lidar place recognition: toolkit and benchmark.",
    )
    parser.add_argument("--version", action="version", version=f"ualpr {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _COMMANDS:
        try:
            module = importlib.import_module(f"ualpr.cli.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"ualpr.cli.{name}":
                raise
            continue
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; a `UalprError` becomes one line on stderr and exit code 2, no traceback."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except UalprError as exc:
        print(f"ualpr: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("ualpr: interrupted; finished outputs are kept, re-run to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

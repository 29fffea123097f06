"""The `ualpr` command. Each sub-command lives in its own module and registers itself here.

A sub-command module defines `register(subparsers)`, which adds its parser and sets
`func=handler`; the handler takes the parsed arguments and returns an exit code (or None for 0).
Every user error, a bad option included, is one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Iterator
from typing import NoReturn

from ualpr import __version__
from ualpr.errors import UalprError

_COMMANDS = ("generate", "prepare", "train", "evaluate", "benchmark", "runtime", "calibrate",
             "combine", "deploy")


class _UsageError(Exception):
    """A command line argparse refused: reported by `main` on one line, exit code 2."""

    def __init__(self, prog: str, message: str) -> None:
        super().__init__(message)
        self.prog = prog


class _Parser(argparse.ArgumentParser):
    """argparse, except that a bad command line raises instead of printing the usage block and
    exiting: `main` reports it on one line like any other user error (sub-parsers are made by
    the same class)."""

    def error(self, message: str) -> NoReturn:
        raise _UsageError(self.prog, message)


def build_parser() -> argparse.ArgumentParser:
    from ualpr.cli.options import HelpFormatter, examples

    parser = _Parser(
        prog="ualpr",
        description="Uncertainty-aware lidar place recognition: toolkit and benchmark.",
        formatter_class=HelpFormatter,
        epilog=examples("ualpr benchmark --config demo --out runs/demo",
                        "ualpr COMMAND --help    (each command's options, defaults, examples)"),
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


def one_line(text: str) -> str:
    """A message as one printable line whatever it holds (newlines, control characters, lone
    surrogates from a file name), so that it can always be written to stderr."""
    text = " ".join(str(text).split("\n"))
    text = text.encode("utf-8", "backslashreplace").decode("utf-8")
    return "".join(c if c.isprintable() else "?" for c in text)


def os_error_line(exc: OSError) -> str:
    """What the file system refused, and where: `DIR/x: No space left on device`."""
    reason = exc.strerror or str(exc) or type(exc).__name__
    if exc.filename is None:
        return reason
    where = exc.filename if exc.filename2 is None else f"{exc.filename} -> {exc.filename2}"
    return f"{where}: {reason}"


def _sub_commands(parser: argparse.ArgumentParser) -> Iterator[argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                yield sub
                yield from _sub_commands(sub)


def command_of(parser: argparse.ArgumentParser, args: argparse.Namespace) -> str:
    """The command a parsed line runs (`ualpr map build`): the prefix of its error lines."""
    func = getattr(args, "func", None)
    return next((sub.prog for sub in _sub_commands(parser) if sub.get_default("func") is func),
                parser.prog)


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; a `UalprError`, a file system error or a bad command line becomes one line
    on stderr, `ualpr COMMAND: error: ...`, and exit code 2, no traceback. SIGTERM stops a
    command as Ctrl-C does (`ualpr.parallel.sigterm_interrupts`)."""
    from ualpr.parallel import Terminated, sigterm_interrupts

    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except _UsageError as exc:
        print(f"{exc.prog}: error: {one_line(str(exc))} (see {exc.prog} --help)",
              file=sys.stderr)
        return 2
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    prog = command_of(parser, args)
    try:
        with sigterm_interrupts():
            return int(args.func(args) or 0)
    except UalprError as exc:
        print(f"{prog}: error: {one_line(str(exc))}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"{prog}: error: {one_line(os_error_line(exc))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        how, code = ("terminated", 143) if isinstance(exc, Terminated) else ("interrupted", 130)
        print(f"{prog}: {how}; finished outputs are kept, re-run to resume", file=sys.stderr)
        return code


if __name__ == "__main__":
    sys.exit(main())

"""The benchmark's console: everything it shows also goes to `OUT/benchmark.log`, and the run
ends with its headline numbers instead of only a path.

Progress bars redraw one line with carriage returns; the log keeps the last state of each line,
so it reads like the console looked once each bar finished.
"""

from __future__ import annotations

import contextlib
import io
import sys
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, TextIO

from ualpr.methods import display_name


class _Log:
    """The log file, opened once its folder exists: a run refused before any work (a bad config)
    leaves no output folder behind, and what it printed before the folder appeared is kept."""

    def __init__(self, path: Path) -> None:
        self.path, self.file, self.early = path, None, []

    def write(self, line: str) -> None:
        if self.file is None and self.path.parent.is_dir():
            self.file = open(self.path, "a", encoding="utf-8")  # noqa: SIM115 - closed in close
            self.file.writelines(self.early)
            self.early.clear()
        if self.file is None:
            self.early.append(line)
        else:
            self.file.write(line)
            self.file.flush()

    def close(self) -> None:
        if self.file is not None:
            self.file.close()


class _Tee(io.TextIOBase):
    """Writes to the console stream as it is, and whole lines (after their last `\\r`) to the
    log."""

    def __init__(self, console: TextIO, log: _Log) -> None:
        self.console, self.log, self.pending = console, log, ""

    def write(self, text: str) -> int:
        self.console.write(text)
        self.pending += text
        *lines, self.pending = self.pending.split("\n")
        for line in lines:
            self.log.write(line.rsplit("\r", 1)[-1] + "\n")
        return len(text)

    def flush(self) -> None:
        self.console.flush()

    def isatty(self) -> bool:  # progress bars ask
        return self.console.isatty()

    @property
    def encoding(self) -> str:  # type: ignore[override]
        return getattr(self.console, "encoding", "utf-8")

    def fileno(self) -> int:
        return self.console.fileno()

    def close_line(self) -> None:
        last = self.pending.rsplit("\r", 1)[-1]
        if last:
            self.log.write(last + "\n")
        self.pending = ""


@contextlib.contextmanager
def logged_console(path: str | Path) -> Iterator[None]:
    """Copy stdout and stderr into `path` (appended: a resumed run adds to its log), from the
    moment its folder exists."""
    log = _Log(Path(path))
    out, err = _Tee(sys.stdout, log), _Tee(sys.stderr, log)
    saved = sys.stdout, sys.stderr
    sys.stdout, sys.stderr = out, err  # type: ignore[assignment]
    try:
        yield
    finally:
        sys.stdout, sys.stderr = saved
        out.close_line()
        err.close_line()
        log.close()


def headline(doc: Mapping[str, Any]) -> str:
    """Mean R@1 / AuROC / AuER (%) of every method over all test sets and over the novel ones,
    per training environment, from a results document (`OUT/results.json`)."""
    lines = []
    for train, methods in doc.get("averages", {}).items():
        lines.append(f"trained on {train}: mean over the test sets (novel sets), in %")
        lines.append(f"  {'method':24s} {'R@1':>13s} {'AuROC':>13s} {'AuER':>13s}")
        for method, groups in methods.items():
            cells = []
            for key in ("recall@1", "auroc", "auer"):
                values = [groups.get(g, {}).get(key) for g in ("all", "novel")]
                text = [("–" if v is None else f"{v:.1f}") for v in values]
                cells.append(f"{text[0]:>6s} {'(' + text[1] + ')':>6s}")
            lines.append(f"  {display_name(method):24s} " + " ".join(cells))
    return "\n".join(lines)

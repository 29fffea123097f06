"""Crash-safe writes and checked reads: the file system as untrusted input.

Writes: a file appears under its final name only once it is complete (`atomic_path`), and the
`.tmp-<pid>-*` leftovers of a killed run are removed by the next one (`remove_stale_temps`). Its
mode follows the umask (0644 under umask 022), whatever the writer created it with (safetensors
creates 0600), so results can be shared as any other file.
Reads: a file is refused before it is read unless it is a regular file of a sensible size
(a FIFO or `/dev/zero` would never end, an 8 GiB "submap" would be read whole), and text must be
UTF-8. Output locations are checked before any work (`check_output_dir`, `check_output_file`), so
a run never ends in a traceback after hours because `--out` names a file.
"""

from __future__ import annotations

import contextlib
import os
import re
import stat
from collections.abc import Iterator
from pathlib import Path

from ualpr.errors import ConfigError, DataFormatError

MAX_TEXT_BYTES = 1 << 30  # location CSVs, pose files, per-query tables: far below this
MAX_CONFIG_BYTES = 16 << 20
_TMP = re.compile(r"^\.tmp-(\d+)-")


def _umask_from_proc() -> int | None:
    """The process's umask from /proc (Linux), read without changing it: `os.umask` can only be
    read by setting it, which lets another thread create a file under the wrong mask meanwhile."""
    try:
        with open("/proc/self/status", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    return None


# Without /proc (macOS): the umask read the racy way, once, while ualpr is imported (before a
# program starts the threads that write files).
_UMASK_AT_IMPORT = _umask_from_proc()
if _UMASK_AT_IMPORT is None:
    _UMASK_AT_IMPORT = os.umask(0o022)
    os.umask(_UMASK_AT_IMPORT)


def file_mode() -> int:
    """The mode `open` gives a new file: 0o666 less the umask (now, where /proc tells it)."""
    umask = _umask_from_proc()
    return 0o666 & ~(_UMASK_AT_IMPORT if umask is None else umask)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary sibling of `path`; rename it onto `path` only if the block succeeds.

    A run killed mid-write leaves at most a `.tmp-*` file, never a truncated file that looks done.
    """
    final = Path(path)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f".tmp-{os.getpid()}-{final.name}")
    try:
        yield tmp
        if tmp.is_file():  # a writer may create it 0600 (safetensors); the final file is not
            os.chmod(tmp, file_mode())
        os.replace(tmp, final)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, OSError):
        return True  # someone else's process (or not ours to judge): leave its file alone
    return True


def remove_stale_temps(folder: str | os.PathLike, recursive: bool = True,
                       of: str | None = None) -> int:
    """Delete the `.tmp-<pid>-*` files that killed runs left in `folder` (and below; or only
    the temporaries of the file named `of`); a file whose process still runs is kept. Returns
    how many were removed."""
    folder = Path(folder)
    if not folder.is_dir():
        return 0
    removed = 0
    walk = os.walk(folder) if recursive else [(str(folder), [], os.listdir(folder))]
    for parent, _, names in walk:
        for name in names:
            m = _TMP.match(name)
            if m and (of is None or name[m.end():] == of) and not _pid_alive(int(m.group(1))):
                with contextlib.suppress(FileNotFoundError, IsADirectoryError):
                    Path(parent, name).unlink()
                    removed += 1
    return removed


# --------------------------------------------------------------------------- output locations
def _blocking_file(path: Path) -> Path | None:
    """The first ancestor of `path` (or `path` itself) that exists and is not a folder."""
    for p in [*reversed(path.parents), path]:
        try:
            st = os.stat(p)
        except FileNotFoundError:
            return None
        except (OSError, ValueError):
            return p
        if not stat.S_ISDIR(st.st_mode):
            return p
    return None


def _nearest_existing(path: Path) -> Path:
    for p in [path, *path.parents]:
        if p.exists():
            return p
    return Path(".")


def check_output_dir(path: str | os.PathLike, option: str = "--out") -> Path:
    """Refuse, before any work, an output folder that is a file, lies under a file, or cannot be
    written; nothing is created."""
    path = Path(path)
    if "\0" in str(path):
        raise ConfigError(f"{option} {path!r}: a path cannot hold a NUL character")
    blocker = _blocking_file(path)
    if blocker == path:
        raise ConfigError(f"{option} {path}: is a file, not a folder")
    if blocker is not None:
        raise ConfigError(f"{option} {path}: cannot be created, {blocker} is a file")
    base = _nearest_existing(path)
    if not os.access(base, os.W_OK | os.X_OK):
        raise ConfigError(f"{option} {path}: {base} is not writable")
    return path


def check_output_file(path: str | os.PathLike, option: str) -> Path:
    """Refuse, before any work, an output file whose place is a folder, lies under a file, or
    cannot be written."""
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"{option} {path}: is a folder, not a file")
    check_output_dir(path.parent, option)
    if path.exists() and not os.access(path, os.W_OK):
        raise ConfigError(f"{option} {path}: is not writable")
    return path


# --------------------------------------------------------------------------- checked reads
def _printable(text: str) -> str:
    text = text.encode("ascii", "backslashreplace").decode("ascii")
    return "".join(c if c.isprintable() else " " for c in text)


def regular_file_size(path: str | os.PathLike, what: str, max_bytes: int,
                      exact: int | None = None, layout: str = "") -> int:
    """The size of `path` from stat, refused unless it is a regular file of at most
    `max_bytes` (or exactly `exact`) bytes: one DataFormatError naming the file."""
    path = Path(path)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise DataFormatError(f"{path}: {what} not found") from None
    except OSError as exc:
        raise DataFormatError(f"{path}: cannot read {what}: {exc.strerror or exc}") from None
    except ValueError as exc:  # an embedded NUL, a name the file system cannot encode
        raise DataFormatError(f"{_printable(str(path))}: not a usable path ({exc})") from None
    if not stat.S_ISREG(st.st_mode):
        kind = "a folder" if stat.S_ISDIR(st.st_mode) else "not a regular file"
        raise DataFormatError(f"{path}: {what} is {kind}")
    if exact is not None and st.st_size != exact:
        raise DataFormatError(f"{path}: expected {exact} bytes{layout}, found {st.st_size}")
    if st.st_size > max_bytes:
        raise DataFormatError(f"{path}: {what} of {st.st_size} bytes, more than the "
                              f"{max_bytes} a {what} may have")
    return st.st_size


def read_regular_file(path: str | os.PathLike, max_bytes: int, what: str,
                      exact: int | None = None, layout: str = "") -> bytes:
    """The bytes of `path`, refused before reading unless it is a regular file of at most
    `max_bytes` (or of exactly `exact`) bytes: one DataFormatError naming the file."""
    path = Path(path)
    regular_file_size(path, what, max_bytes, exact, layout)
    try:
        with open(path, "rb") as f:
            data = f.read(max_bytes + 1)
    except OSError as exc:
        raise DataFormatError(f"{path}: cannot read {what}: {exc.strerror or exc}") from None
    if len(data) > max_bytes or (exact is not None and len(data) != exact):
        raise DataFormatError(f"{path}: {what} changed size while it was read")
    return data


def read_text_checked(path: str | os.PathLike, what: str,
                      max_bytes: int = MAX_TEXT_BYTES) -> str:
    """A UTF-8 text file (a byte-order mark is dropped); anything else is one DataFormatError
    naming the file and where the bad bytes are."""
    data = read_regular_file(path, max_bytes, what)
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise DataFormatError(f"{path}: {what} is not UTF-8 text (byte {exc.start}, line "
                              f"{line})") from None


def read_csv_rows(path: str | os.PathLike, what: str,
                  max_bytes: int = MAX_TEXT_BYTES) -> list[list[str]]:
    """The rows of a UTF-8 CSV file; an unreadable file, bad bytes or a malformed row (a field
    over the csv module's limit, a stray quote) is one DataFormatError naming file and line."""
    import csv
    import io

    reader = csv.reader(io.StringIO(read_text_checked(path, what, max_bytes)))
    try:
        return list(reader)
    except csv.Error as exc:
        raise DataFormatError(f"{path}: line {reader.line_num}: not a readable CSV row "
                              f"({exc})") from None


def read_json(path: str | os.PathLike, what: str, max_bytes: int = MAX_CONFIG_BYTES) -> dict:
    """A JSON object from a UTF-8 file; bad bytes, bad JSON (however deep) or another top-level
    type is one DataFormatError naming the file."""
    import json

    text = read_text_checked(path, what, max_bytes)
    try:
        record = json.loads(text)
    except ValueError as exc:
        raise DataFormatError(f"{path}: {what} is not valid JSON ({str(exc)[:200]})") from None
    except RecursionError:
        raise DataFormatError(f"{path}: {what} is nested too deep") from None
    if not isinstance(record, dict):
        raise DataFormatError(f"{path}: {what} must be a JSON object, found "
                              f"{type(record).__name__}")
    return record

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
from typing import Any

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

    A run killed mid-write leaves at most a `.tmp-*` file, never a truncated file that looks done;
    a write the file system refuses (a full disk) leaves nothing, and its error names `path`.
    """
    final = Path(path)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f".tmp-{os.getpid()}-{final.name}")
    try:
        yield tmp
        if tmp.is_file():  # a writer may create it 0600 (safetensors); the final file is not
            os.chmod(tmp, file_mode())
        os.replace(tmp, final)
    except OSError as exc:
        if exc.filename is None:  # a failed write() names no file: say which one it was
            raise OSError(exc.errno, f"cannot write it: {exc.strerror or exc}",
                          str(final)) from exc
        raise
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
    _probe_write(base, path, option)
    return path


def _probe_write(folder: Path, path: Path, option: str) -> None:
    """Create and remove a file in `folder`: a read-only mount, a full disk or a quota refuse
    it, which `os.access` cannot see (as root it says yes to everything)."""
    probe = folder / f".tmp-{os.getpid()}-write-probe"
    try:
        os.close(os.open(probe, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600))
    except FileExistsError:
        return  # this process's own probe of a moment ago (another thread): writable
    except OSError as exc:
        raise ConfigError(f"{option} {path}: cannot write in {folder} "
                          f"({exc.strerror or exc})") from None
    with contextlib.suppress(OSError):
        os.unlink(probe)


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


# --------------------------------------------------------------------------- one writer per folder
LOCK_NAME = ".ualpr.lock"
HOLDER_NAME = ".ualpr.lock.json"
LOCK_FILES = (LOCK_NAME, HOLDER_NAME)  # not a run's contents: what a folder holds skips them


def _holder(folder: Path) -> str:
    """Who holds `folder`'s lock, as its holder wrote it."""
    try:
        record = read_json(folder / HOLDER_NAME, "lock holder")
    except DataFormatError:
        return "another process (it is starting, or wrote no record)"
    return (f"`{record.get('command', 'ualpr')}`, process {record.get('pid', '?')} on "
            f"{record.get('host', '?')}, started {record.get('started', '?')}")


@contextlib.contextmanager
def output_lock(folder: str | os.PathLike, command: str, option: str = "--out") -> Iterator[Path]:
    """Hold output folder `folder` for this process while the block runs: a second `ualpr`
    process on the same folder is refused at once, naming the holder (process id, host, start
    time), so two runs never interleave their steps.

    The lock is an OS file lock (`filelock`): it goes with the process however that ends (Ctrl-C,
    SIGTERM, SIGKILL), so a dead holder never blocks a re-run. A folder the block created and
    left with nothing in it but the lock is removed again."""
    import datetime
    import json
    import socket

    from filelock import FileLock, Timeout

    folder = Path(folder)
    created = not folder.exists()
    folder.mkdir(parents=True, exist_ok=True)
    lock = FileLock(str(folder / LOCK_NAME), timeout=0)
    try:
        lock.acquire()
    except Timeout:
        raise ConfigError(f"{option} {folder}: in use by {_holder(folder)}; wait for it to end "
                          "or stop it (two runs in one folder would interleave their steps)"
                          ) from None
    try:
        write_text_atomic(folder / HOLDER_NAME, json.dumps({
            "command": command, "pid": os.getpid(), "host": socket.gethostname(),
            "started": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        }) + "\n")
        yield folder
    finally:
        with contextlib.suppress(OSError):
            (folder / HOLDER_NAME).unlink()
        lock.release()
        if created:
            with contextlib.suppress(OSError):
                if {p.name for p in folder.iterdir()} <= set(LOCK_FILES):
                    (folder / LOCK_NAME).unlink(missing_ok=True)
                    folder.rmdir()


# --------------------------------------------------------------------------- records
def relative_paths(value: Any, start: str | os.PathLike) -> Any:
    """`value` with every path in it relative to the folder `start` (where the record that holds
    it is written): `Path` objects (a relative one is relative to the working folder) and
    absolute path strings, in dicts, lists and tuples alike, become POSIX strings; other strings
    are left as they are. A record written so (a summary, a threshold) names no machine's
    layout, and stays right when its folder moves together with what it names."""
    if isinstance(value, dict):
        return {k: relative_paths(v, start) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [relative_paths(v, start) for v in value]
    if isinstance(value, os.PathLike) or (isinstance(value, str) and os.path.isabs(value)):
        path = os.path.abspath(os.fspath(value))
        try:
            return Path(os.path.relpath(path, os.path.abspath(start))).as_posix()
        except ValueError:  # another drive (Windows): the name is all that is portable
            return Path(path).name
    return value

"""Worker processes that stop cleanly: the one pattern `generate` and `prepare` share, and
SIGTERM handled as Ctrl-C is.

`multiprocessing.Pool.terminate` after a worker's error can deadlock against the pool's task
feeder thread blocked on a full pipe (CI hung there once). `map_in_workers` uses a
`ProcessPoolExecutor` instead: on a worker's error or the caller stopping early, the tasks not
yet started are cancelled and the running ones finish before the error propagates; on an
interrupt (Ctrl-C, or SIGTERM under `sigterm_interrupts`) the workers are ended at once, since
what they were writing is a temporary the next run removes.

A `kill`, a `timeout` or a container stop sends SIGTERM to the command alone, whose default
action ends it without a word and leaves its workers running. `sigterm_interrupts` turns SIGTERM
into `Terminated`, a `KeyboardInterrupt`, so a command stops as on Ctrl-C: workers ended, locks
released, finished outputs kept. Workers also end with their parent however it dies (Linux:
the parent-death signal), so none is left behind by a SIGKILL.
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from typing import Any, TypeVar

T = TypeVar("T")
R = TypeVar("R")

_PR_SET_PDEATHSIG = 1  # prctl(2)


class Terminated(KeyboardInterrupt):
    """SIGTERM arrived: the command stops as it does on Ctrl-C."""


def _raise_terminated(signum: int, frame: Any) -> None:
    raise Terminated


@contextlib.contextmanager
def sigterm_interrupts() -> Iterator[None]:
    """Within the block, SIGTERM raises `Terminated` in the main thread (elsewhere, where no
    handler can be set, nothing changes); the previous handler is restored after it."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _end_with_parent(parent: int) -> None:
    """In a worker of process `parent`: SIGTERM ends it (not the handler inherited from its
    parent), and so does its parent's death, on Linux (prctl PR_SET_PDEATHSIG); a parent gone
    already ends it now."""
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
        if os.getppid() != parent:  # the parent died before the signal was asked for
            os._exit(1)


def _init_worker(parent: int, initializer: Callable[..., Any] | None, initargs: tuple) -> None:
    _end_with_parent(parent)
    if initializer is not None:
        initializer(*initargs)


def map_in_workers(
    fn: Callable[[T], R], tasks: Iterable[T], workers: int, *,
    initializer: Callable[..., Any] | None = None, initargs: tuple = (), chunksize: int = 1,
    start_method: str | None = None,
) -> Iterator[R]:
    """`fn(task)` for every task in `workers` processes, in task order."""
    context = multiprocessing.get_context(start_method)
    pool = ProcessPoolExecutor(workers, mp_context=context, initializer=_init_worker,
                               initargs=(os.getpid(), initializer, initargs))
    try:
        yield from pool.map(fn, tasks, chunksize=chunksize)
    except KeyboardInterrupt:
        # the executor has no public way to end its workers (Python 3.14 adds one)
        for process in list((getattr(pool, "_processes", None) or {}).values()):
            with contextlib.suppress(OSError, ValueError, AttributeError):
                process.terminate()
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    except BaseException:
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    pool.shutdown(wait=True)

"""Worker processes that stop cleanly: the one pattern `generate` and `prepare` share.

`multiprocessing.Pool.terminate` after a worker's error can deadlock against the pool's task
feeder thread blocked on a full pipe (CI hung there once). `map_in_workers` uses a
`ProcessPoolExecutor` instead: on any error, an interrupt or the caller stopping early, the
tasks not yet started are cancelled and the running ones finish before the error propagates.
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from typing import Any, TypeVar

T = TypeVar("T")
R = TypeVar("R")


def map_in_workers(
    fn: Callable[[T], R], tasks: Iterable[T], workers: int, *,
    initializer: Callable[..., Any] | None = None, initargs: tuple = (), chunksize: int = 1,
    start_method: str | None = None,
) -> Iterator[R]:
    """`fn(task)` for every task in `workers` processes, in task order."""
    context = multiprocessing.get_context(start_method)
    pool = ProcessPoolExecutor(workers, mp_context=context, initializer=initializer,
                               initargs=initargs)
    try:
        yield from pool.map(fn, tasks, chunksize=chunksize)
    except BaseException:
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    pool.shutdown(wait=True)

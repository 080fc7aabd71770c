"""Closed-loop work in spawned processes that always end: the one pool loop of ``moedrive demo`` and ``study``."""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Iterable, Iterator
from typing import Any


def imap_spawned(fn: Callable[[Any], Any], tasks: Iterable[Any], workers: int) -> Iterator[Any]:
    """Yield ``fn(task)`` for each task (in completion order) from ``workers`` spawned processes.

    Leaving a ``with Pool`` block terminates the workers, and SDL (the simulator's renderer) catches SIGTERM in
    them: a worker that rendered would never exit. So the workers inherit ``SDL_NO_SIGNAL_HANDLERS``, and on
    success the pool is closed and joined (the workers exit on their own); on an error, or when the consumer
    stops early, it is terminated.
    """
    os.environ.setdefault("SDL_NO_SIGNAL_HANDLERS", "1")
    pool = multiprocessing.get_context("spawn").Pool(workers)
    try:
        yield from pool.imap_unordered(fn, tasks)
        pool.close()
    except BaseException:
        pool.terminate()
        raise
    finally:
        pool.join()

"""Fixtures shared by the test suite; reusable helpers live in moedrive.testing."""

from __future__ import annotations

import contextlib
import gc
import logging
import multiprocessing
import os
import signal
import time

import pytest

if os.environ.get(
    "PYTEST_XDIST_WORKER"
):  # `make test` runs the suite in one worker per core: one torch thread
    os.environ["OMP_NUM_THREADS"] = "1"  # each, in this process and every subprocess it starts (two threads
    # per worker on two cores made a torch-bound test up to 4x slower, spinning against the other worker)

from moedrive.testing import random_batch  # noqa: E402  (imports torch: after the thread count is set)

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(scope="session", autouse=True)
def user_cache_in_the_runs_temp_folder(tmp_path_factory):
    """The frame cache's default base (``$XDG_CACHE_HOME/moedrive``) in pytest's temp folder, for this process and
    the commands it starts: a test run leaves nothing in the user's ~/.cache (a study test builds a cache there)."""
    previous = os.environ.get("XDG_CACHE_HOME")
    os.environ["XDG_CACHE_HOME"] = str(tmp_path_factory.mktemp("xdg-cache"))
    yield
    if previous is None:
        os.environ.pop("XDG_CACHE_HOME", None)
    else:
        os.environ["XDG_CACHE_HOME"] = previous


@pytest.fixture
def tiny_batch():
    return random_batch()


def _live_children() -> dict[int, str]:
    return {child.pid: child.name for child in multiprocessing.active_children() if child.pid}


@pytest.fixture(autouse=True)
def no_child_process_outlives_its_test():
    """A test that leaves a multiprocessing child (a loader worker, a pool) running fails, naming it.

    Loader workers ignore SIGTERM (moedrive.training.datamodule.worker_init): one still alive when pytest exits
    makes multiprocessing's exit handler wait on it forever, and the run never ends (a CI timeout with every
    test green). Children are given a moment and a garbage collection to go, as an iterator's finaliser would.
    """
    before = set(_live_children())
    yield
    left = {pid: name for pid, name in _live_children().items() if pid not in before}
    deadline = time.monotonic() + 5.0
    while left and time.monotonic() < deadline:
        gc.collect()
        time.sleep(0.1)
        left = {pid: name for pid, name in _live_children().items() if pid not in before}
    if left:
        for pid in left:
            _kill(pid)
        pytest.fail(f"the test left {len(left)} child process(es) running: {sorted(left.values())}")


def _kill(pid: int) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.kill(pid, signal.SIGKILL)


def pytest_collection_modifyitems(config, items):
    """Tests marked ``slow`` first, ``slow(rank=0)`` (the study end to end, the longest module) before the other
    slow ones, in collection order otherwise: the workers of ``make test`` start the longest modules first, so
    that no long module is left to run alone at the end."""

    def key(item: pytest.Item) -> tuple[int, int]:
        slow = item.get_closest_marker("slow")
        return (1, 0) if slow is None else (0, slow.kwargs.get("rank", 1))

    items.sort(key=key)


def pytest_unconfigure(config):
    """Whatever child is still alive at the end is killed, so that the interpreter's exit cannot hang on it."""
    for pid in _live_children():
        _kill(pid)
    multiprocessing.active_children()  # reap them


def _own_handlers(logger: logging.Logger) -> list[logging.Handler]:
    """The handlers on ``logger`` that are not pytest's (its capture handlers come and go with each phase)."""
    return [h for h in logger.handlers if not type(h).__module__.startswith("_pytest")]


@pytest.fixture(autouse=True)
def logging_handlers_do_not_outlive_their_test():
    """Handlers a test's in-process run added to the root logger (Hydra's job log file and console) are closed
    and removed when it ends: left behind, every later log record of the session is written to a file of a
    deleted temp folder (an error at the next warning) or to a closed captured stream."""
    root = logging.getLogger()
    before = set(_own_handlers(root))
    level = root.level
    yield
    for handler in _own_handlers(root):
        if handler not in before:
            root.removeHandler(handler)
            handler.close()
    root.setLevel(level)

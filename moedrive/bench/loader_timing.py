"""Data-path speed: the real loader against the bare cost of decoding the same frames.

:class:`LoaderTimer` times epochs of a ``DataLoader`` over :class:`Bench2DriveDataset` with the collate of training
(:func:`moedrive.data.slots.loader_collate`); :class:`DecodeTimer` times only the decoding of the same frames --
the source JPEGs (decode + resize) or, with ``source="cache"``, the frame cache's entries (read + check + decode)
-- with the same number of worker processes. Their ratio says how much the dataset adds on top of decoding (index
lookups, tensor building, collation, inter-process transfer). Both measure a warm steady state: worker processes
are started and warmed up before any clock starts, and idle when it does, so nothing is done outside the timed
part. :func:`compare_loader_to_decode` alternates the two, each started once, round after round (what the
benchmark reports); one timed pass is ``with LoaderTimer(...) as t: t.epoch()`` (``DecodeTimer``: ``t.run()``).

Each result has two rates: ``samples_per_s`` (wall clock) and ``samples_per_cpu_s`` (samples per CPU-second of
the processes that produce the samples: the worker processes, read from ``/proc/<pid>/task/*/schedstat``, or this
process when there are none). On a shared machine the wall-clock rate mostly measures how long the scheduler kept the
workers waiting; CPU time measures the work done, so the ratio of two CPU rates is what the benchmark compares
(``None`` where ``/proc`` is unavailable). The consuming process (the trainer receiving batches) is not counted:
it runs on its own core in parallel with the workers, as in training.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import TYPE_CHECKING, Any

import numpy as np

from moedrive.data.bench2drive.cache_report import sample_rates
from moedrive.data.bench2drive.camera import chw_array, open_camera_jpeg

if TYPE_CHECKING:
    from moedrive.data.bench2drive.dataset import Bench2DriveDataset

_TICK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def _task_cpu_seconds(pid: int) -> float:
    """CPU seconds of every thread of ``pid``: ``schedstat`` (nanoseconds), else ``stat`` (clock ticks)."""
    try:
        total = 0
        for task in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{task}/schedstat") as f:
                total += int(f.read().split()[0])
        if total > 0:
            return total / 1e9
    except (OSError, ValueError, IndexError):
        pass
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / _TICK  # utime, stime (fields 14 and 15 of stat)


def process_cpu_seconds(pids: Iterable[int]) -> float | None:
    """CPU seconds of the live processes ``pids`` (``None`` if one cannot be read)."""
    total = 0.0
    for pid in pids:
        try:
            total += _task_cpu_seconds(pid)
        except (OSError, ValueError, IndexError):
            return None
    return total


class _CpuClock:
    """CPU seconds of the worker processes ``pids`` (of this process when there are none), between
    :meth:`start` and :meth:`stop`."""

    def __init__(self, pids: Sequence[int]) -> None:
        self.pids = list(pids)

    def _now(self) -> float | None:
        return process_cpu_seconds(self.pids) if self.pids else time.process_time()

    def start(self) -> None:
        self._start = self._now()

    def stop(self) -> float | None:
        end = self._now()
        if self._start is None or end is None:
            return None
        return end - self._start


def _dataset(root: str | os.PathLike[str], split: str, cfg: Mapping[str, Any] | None) -> Bench2DriveDataset:
    from moedrive.data.bench2drive.dataset import build_bench2drive_dataset

    return build_bench2drive_dataset({"root": str(root), **(cfg or {})}, split)


class _Phases:
    """A sampler whose epochs list ``warm`` until :attr:`phase` is set to ``"timed"``."""

    def __init__(self, warm: list[int], timed: list[int]) -> None:
        self.lists = {"warm": warm, "timed": timed}
        self.phase = "warm"

    def __iter__(self):
        return iter(self.lists[self.phase])

    def __len__(self) -> int:
        return len(self.lists[self.phase])


class LoaderTimer:
    """The training loader (``DataLoader`` + the training collate, persistent workers) over one dataset, timed
    epoch by epoch: :meth:`epoch` returns the rates of one epoch of ``n_batches`` batches.

    A warm-up epoch as long as the batches in flight (two per worker, the one decoding, the one consumed) starts
    the workers, touches every code path and makes the workers' batch segments (:mod:`moedrive.data.slots`), as in
    a long epoch; when an epoch is over the workers are idle, so all the work of the next one (its prefetch
    included) falls inside its clock.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        split: str = "train",
        workers: int = 0,
        batch_size: int = 32,
        n_batches: int = 20,
        *,
        cfg: Mapping[str, Any] | None = None,
    ) -> None:
        from torch.utils.data import DataLoader

        from moedrive.data.slots import loader_collate

        self.dataset = dataset = _dataset(root, split, cfg)
        self.workers, self.batch_size, self.split = workers, batch_size, split
        warm_batches = 2 * max(workers, 1) + 2
        self._sampler = _Phases(
            warm=[k % len(dataset) for k in range(warm_batches * batch_size)],
            timed=[k % len(dataset) for k in range(n_batches * batch_size)],
        )
        self.loader = DataLoader(
            dataset,
            batch_size=batch_size,
            sampler=self._sampler,
            num_workers=workers,
            persistent_workers=workers > 0,
            collate_fn=loader_collate(workers),
        )
        for _ in self.loader:
            pass
        self._sampler.phase = "timed"
        iterator = self.loader._iterator
        self.pids = [w.pid for w in getattr(iterator, "_workers", [])] if workers > 0 else []

    def epoch(self) -> dict[str, Any]:
        from moedrive.types import IMAGE

        clock = _CpuClock(self.pids)
        clock.start()
        start = time.perf_counter()
        samples = sum(batch[IMAGE].shape[0] for batch in self.loader)
        seconds = time.perf_counter() - start
        return {
            **sample_rates(samples, seconds, clock.stop()),
            "workers": self.workers,
            "batch_size": self.batch_size,
            "split": self.split,
            "image_size": list(self.dataset.image_size),
            "source": "frame cache" if self.dataset._cache is not None else "jpeg",
        }

    def close(self) -> None:
        iterator = getattr(self.loader, "_iterator", None)
        if iterator is not None and hasattr(iterator, "_shutdown_workers"):
            iterator._shutdown_workers()
        self.loader = None  # type: ignore[assignment]

    def __enter__(self) -> LoaderTimer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


_WORKER_STATE: dict[str, Any] = {}


def _out(n: int, shape: Sequence[int]) -> np.ndarray:
    """This process's output batch (``uint8 [n, 3, H, W]``), reused: the bound pays no allocation, and writes each
    frame of a chunk to its own place in memory, as a batch is written."""
    out = _WORKER_STATE.get("out")
    if out is None or out.shape[0] < n or out.shape[1:] != (3, *shape):
        out = _WORKER_STATE["out"] = np.empty((n, 3, *shape), dtype=np.uint8)
    return out


def _set_worker_state(state: dict[str, Any]) -> None:
    """A decode process's state (a pool process's initializer: unpickled once per process)."""
    _WORKER_STATE.clear()
    _WORKER_STATE.update(state)


def _decode_chunk(paths: Sequence[str]) -> int:
    """Decode + resize + pack to ``[3, H, W]`` (what the loader does for each frame, and nothing else)."""
    size, crop = _WORKER_STATE["image_size"], _WORKER_STATE["crop"]
    out = _out(len(paths), size)
    for k, path in enumerate(paths):
        chw_array(open_camera_jpeg(path, size, crop), out[k])
    return len(paths)


def _decode_cache_chunk(items: Sequence[tuple[int, int]]) -> int:
    """Read + check + decode cache entries into a reused batch buffer."""
    cache = _WORKER_STATE["cache"]
    out = _out(len(items), cache.shape)
    for k, (clip, row) in enumerate(items):
        cache.read_into(clip, row, out[k])
    return len(items)


class DecodeTimer:
    """The decode bound of the loader's frames, in ``workers`` processes started once: :meth:`run` times one pass
    over ``n_images`` frames.

    ``source="jpeg"``: decode + resize the source JPEGs and pack them to ``[3, H, W]``; ``source="cache"``: read,
    CRC-check and decode the frame cache's entries. The frames are those :class:`LoaderTimer` reads (same split
    order, same size and crop); each process decodes chunks of ``chunk`` frames (a batch) into one reused
    ``[chunk, 3, H, W]`` buffer, frame ``k`` of a chunk into its row ``k`` as the loader writes a batch, and returns
    only a count -- no dataset, tensors, allocation or transfer.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        split: str = "train",
        workers: int = 0,
        n_images: int = 640,
        *,
        cfg: Mapping[str, Any] | None = None,
        chunk: int = 8,
        source: str = "jpeg",
    ) -> None:
        if source not in ("jpeg", "cache"):
            raise ValueError(f"source must be 'jpeg' or 'cache', got {source!r}")
        dataset = _dataset(root, split, {**(cfg or {}), "cache": source == "cache"})
        self.size, self.split, self.workers, self.source = dataset.image_size, split, workers, source
        n = len(dataset)
        if source == "cache":
            if dataset._cache is None:
                raise ValueError(
                    f"no frame cache for {root} at {self.size[0]}x{self.size[1]}: build it first"
                )
            state: dict[str, Any] = {"cache": dataset._cache}
            items: list[Any] = [
                (int(dataset._clip[k % n]), int(dataset._cache_row[k % n])) for k in range(n_images)
            ]
            self._fn: Any = _decode_cache_chunk
        else:
            state = {"image_size": dataset.image_size, "crop": dataset.crop}
            items = [dataset.image_path(k % n) for k in range(n_images)]
            self._fn = _decode_chunk
        self._chunks = [items[i : i + chunk] for i in range(0, len(items), chunk)]
        self._pool: ProcessPoolExecutor | None = None
        if workers > 0:
            self._pool = ProcessPoolExecutor(
                max_workers=workers, initializer=_set_worker_state, initargs=(state,)
            )
            list(self._pool.map(self._fn, [items[:1]] * workers))  # start them, warm them up
            self.pids = list(self._pool._processes)
        else:
            _set_worker_state(state)
            self._fn(items[:chunk])  # warm-up
            self.pids = []

    def run(self) -> dict[str, Any]:
        clock = _CpuClock(self.pids)
        clock.start()
        start = time.perf_counter()
        if self._pool is not None:
            decoded = sum(self._pool.map(self._fn, self._chunks))
        else:
            decoded = sum(self._fn(c) for c in self._chunks)
        seconds = time.perf_counter() - start
        return {
            **sample_rates(decoded, seconds, clock.stop()),
            "workers": self.workers,
            "split": self.split,
            "image_size": list(self.size),
            "source": self.source,
        }

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None
        _WORKER_STATE.clear()

    def __enter__(self) -> DecodeTimer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def compare_loader_to_decode(
    root: str | os.PathLike[str],
    split: str,
    workers: int,
    batch_size: int,
    n_batches: int,
    rounds: int,
    *,
    cfg: Mapping[str, Any] | None = None,
    source: str = "jpeg",
    deadline: float | None = None,
    log: Any = None,
) -> dict[str, list[dict[str, Any]]]:
    """``rounds`` alternations of one loader epoch and one decode-bound pass over the same frames, with the same
    workers, each started once: consecutive measurements are a second apart, so a change of the machine's speed
    (a shared host) hits both cases of a round alike. Returns the rates per round of ``"loader"`` and
    ``"decode_bound"`` (the loader first in even rounds). Stops after three rounds once ``deadline``
    (``time.perf_counter()``) has passed.
    """
    results: dict[str, list[dict[str, Any]]] = {"loader": [], "decode_bound": []}
    with (
        LoaderTimer(root, split, workers, batch_size, n_batches, cfg=cfg) as loader,
        DecodeTimer(
            root, split, workers, batch_size * n_batches, cfg=cfg, chunk=batch_size, source=source
        ) as decode,
    ):
        for r in range(rounds):
            if r >= 3 and deadline is not None and time.perf_counter() > deadline:
                break
            if log is not None:
                log(f"  round {r + 1}/{rounds} ({workers} worker(s), {batch_size * n_batches} samples)")
            for case in ("loader", "decode_bound") if r % 2 == 0 else ("decode_bound", "loader"):
                results[case].append(loader.epoch() if case == "loader" else decode.run())
    return results

"""Exact resume: a data order that is a function of ``(seed, epoch)``, and every RNG saved with the checkpoint.

The train loader is a :class:`ResumableDataLoader` over a :class:`ResumableSampler`: the shuffle of epoch ``e``
is a pure function of ``(seed, e)`` (torch's ``DistributedSampler`` scheme, which also shards it under DDP), and
the loader implements Lightning's ``state_dict``/``load_state_dict`` protocol, so Lightning stores its position
in ``checkpoint["loops"]["fit_loop"]["state_dict"]["combined_loader"]`` and a mid-epoch resume continues with the
very next batch. :class:`RandomStateCheckpoint` stores every RNG (Python, NumPy, torch CPU and CUDA) in
``checkpoint["callbacks"]``.
"""

from __future__ import annotations

import atexit
import contextlib
import logging
import multiprocessing.queues
import random
import weakref
from collections.abc import Mapping
from typing import Any

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset
from torch.utils.data.dataloader import _MultiProcessingDataLoaderIter
from torch.utils.data.distributed import DistributedSampler

log = logging.getLogger("moedrive")


class ResumableSampler(DistributedSampler):
    """A shuffled order that depends on ``(seed, epoch)`` only, and can start an epoch part-way through.

    Subclassing ``DistributedSampler`` makes Lightning keep it under DDP (it already shards across
    ``num_replicas``) instead of wrapping the loader; Lightning calls :meth:`set_epoch` at each epoch start.
    ``len`` stays the full epoch's length, so Lightning's batch counters are those of the uninterrupted run.
    """

    def __init__(
        self, dataset: Dataset, num_replicas: int = 1, rank: int = 0, shuffle: bool = True, seed: int = 0
    ) -> None:
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=shuffle, seed=seed)
        self._skip = 0

    def skip_next(self, num_indices: int) -> None:
        """Leave out the first ``num_indices`` indices of the next iteration (a resumed epoch)."""
        self._skip = max(0, int(num_indices))

    def __iter__(self):  # type: ignore[override]
        indices = list(super().__iter__())
        skip, self._skip = self._skip, 0
        return iter(indices[skip:])


_LIVE_ITERATORS: weakref.WeakSet[Any] = weakref.WeakSet()
_QUEUE_SENTINEL = getattr(multiprocessing.queues, "_sentinel", object())
_EXIT_HOOK = False


def _stop_live_workers() -> None:
    """Shut the workers of every loader iterator still alive down, as torch does when an iterator is freed.

    Loader workers ignore SIGTERM (:func:`moedrive.training.datamodule.worker_init`), and multiprocessing's own exit
    handler terminates daemonic children with SIGTERM and then joins them: it would wait forever on the workers of
    an iterator that is still referenced when the interpreter exits (torch registers such a hook itself only for
    persistent workers with pinned memory). Registered after multiprocessing's handler, so it runs first.
    """
    for iterator in list(_LIVE_ITERATORS):
        with contextlib.suppress(Exception):
            iterator._shutdown_workers()


def _cannot_send(queue: Any) -> bool:
    """Whether ``queue`` (a ``multiprocessing.Queue``) will never send what is put on it now: its finaliser has
    run (the feeder thread's stop sentinel is queued, or the thread has ended). False where the internals differ."""
    thread, buffer = getattr(queue, "_thread", None), getattr(queue, "_buffer", None)
    if thread is None or buffer is None:
        return False
    return not thread.is_alive() or any(item is _QUEUE_SENTINEL for item in list(buffer))


def _first_join_skipped(worker: Any) -> Any:
    """``worker.join`` that returns at once the first time (and restores itself): torch's shutdown then goes on
    to its fallback, which (with ``terminate = kill``) kills and joins the worker after it has stopped watching
    the workers' exits, so that the kill is not reported as a failed worker."""
    join = worker.join

    def skipped(timeout: float | None = None) -> None:
        worker.join = join

    return skipped


class _EndsStragglers(_MultiProcessingDataLoaderIter):
    """torch's multi-process iterator, whose shutdown ends a worker that did not stop in time with SIGKILL.

    torch falls back to SIGTERM, which moedrive's workers ignore (:func:`moedrive.training.datamodule.worker_init`).
    A worker misses its stop message when the garbage collector frees the iterator as part of a reference cycle:
    the collector runs the index queues' finalisers (which end their feeder threads) before the iterator's own,
    so the ``None`` it puts on each queue is never sent, and the worker would wait for indices until the
    interpreter's exit handler hangs on it. Such workers are killed at once (torch would first wait 5 s for each).
    """

    def _shutdown_workers(self) -> None:
        workers = getattr(self, "_workers", ())
        unreachable = any(_cannot_send(q) for q in getattr(self, "_index_queues", ()))
        for worker in workers:
            # torch's last resort is SIGTERM, then a 5 s join: our workers ignore SIGTERM, so that wait would
            # always run out; SIGKILL ends them at once
            worker.terminate = worker.kill
            if unreachable:  # freed in a cycle: the stop message never arrives, so torch's first 5 s join
                worker.join = _first_join_skipped(worker)  # would run out too
        super()._shutdown_workers()
        for worker in getattr(self, "_workers", ()):
            if worker.is_alive():
                worker.kill()
                worker.join(timeout=5.0)


class StopsWorkersAtExit(DataLoader):
    """A ``DataLoader`` whose worker processes are shut down when the interpreter exits (see
    :func:`_stop_live_workers`), whoever still holds its iterator, and also when the iterator is freed by the
    garbage collector (see :class:`_EndsStragglers`)."""

    def _get_iterator(self):  # type: ignore[override]
        global _EXIT_HOOK
        iterator = super()._get_iterator()
        if type(iterator) is _MultiProcessingDataLoaderIter:
            iterator.__class__ = _EndsStragglers
        if self.num_workers > 0:
            _LIVE_ITERATORS.add(iterator)
            if not _EXIT_HOOK:
                atexit.register(_stop_live_workers)
                _EXIT_HOOK = True
        return iterator


class ResumableDataLoader(StopsWorkersAtExit):
    """A ``DataLoader`` whose position Lightning saves and restores (its ``_Stateful`` protocol).

    The position is the number of batches the *trainer* has finished in the current epoch, read from the fit
    loop at save time: a count of batches handed out would be wrong by the batch Lightning prefetches. The
    loader's own generator (re-seeded from ``(seed, epoch)`` per epoch) gives the worker seeds, so iterating it
    never draws from the global RNG that dropout uses.
    """

    trainer: L.Trainer | None = None

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        if not isinstance(self.sampler, ResumableSampler):
            raise TypeError("ResumableDataLoader needs a ResumableSampler (sampler=...)")
        if self.generator is None:
            self.generator = torch.Generator()

    def __iter__(self):  # type: ignore[override]
        sampler: ResumableSampler = self.sampler  # type: ignore[assignment]
        self.generator.manual_seed(int(sampler.seed) * 1_000_003 + int(sampler.epoch))
        return super().__iter__()

    def _batches_done(self) -> tuple[int, bool]:
        trainer = self.trainer
        if trainer is None:
            return 0, False
        done = int(trainer.fit_loop.epoch_loop.batch_progress.current.processed)
        total = trainer.num_training_batches
        return done, bool(total != float("inf") and done >= total)

    def state_dict(self) -> dict[str, Any]:
        sampler: ResumableSampler = self.sampler  # type: ignore[assignment]
        batches, epoch_done = self._batches_done()
        return {
            "epoch": int(sampler.epoch),
            "batches": batches,
            "epoch_done": epoch_done,
            "seed": int(sampler.seed),
            "num_samples": len(self.dataset),  # type: ignore[arg-type]
            "batch_size": int(self.batch_size or 1),
            "num_replicas": int(sampler.num_replicas),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        sampler: ResumableSampler = self.sampler  # type: ignore[assignment]
        mine = {
            "seed": int(sampler.seed),
            "num_samples": len(self.dataset),  # type: ignore[arg-type]
            "batch_size": int(self.batch_size or 1),
            "num_replicas": int(sampler.num_replicas),
        }
        changed = {k: (state.get(k), v) for k, v in mine.items() if state.get(k) != v}
        if changed:
            log.warning(
                "the checkpoint's data order was saved with %s; this run differs, so the resumed epoch does "
                "not repeat the interrupted run's batches exactly",
                ", ".join(f"{k}={old} (now {new})" for k, (old, new) in changed.items()),
            )
        epoch, batches = int(state.get("epoch", 0)), int(state.get("batches", 0))
        if state.get("epoch_done"):
            sampler.set_epoch(epoch + 1)
            sampler.skip_next(0)
        else:
            sampler.set_epoch(epoch)
            sampler.skip_next(batches * int(self.batch_size or 1))


# -- random state ----------------------------------------------------------------------------------------------
def capture_rng_states() -> dict[str, Any]:
    """Every global RNG as plain types and tensors (a checkpoint stays loadable with ``weights_only=True``)."""
    version, mt_state, gauss = random.getstate()
    np_name, np_keys, np_pos, np_has_gauss, np_gauss = np.random.get_state()
    states: dict[str, Any] = {
        "python": [int(version), list(mt_state), gauss],
        "numpy": [str(np_name), torch.from_numpy(np.asarray(np_keys, dtype=np.int64)), int(np_pos)],
        "numpy_gauss": [int(np_has_gauss), float(np_gauss)],
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        states["cuda"] = torch.cuda.get_rng_state_all()
    return states


def restore_rng_states(states: Mapping[str, Any]) -> None:
    if "python" in states:
        version, mt_state, gauss = states["python"]
        random.setstate((int(version), tuple(int(x) for x in mt_state), gauss))
    if "numpy" in states:
        name, keys, pos = states["numpy"]
        has_gauss, gauss = states.get("numpy_gauss", (0, 0.0))
        np.random.set_state(
            (str(name), np.asarray(keys, dtype=np.uint32), int(pos), int(has_gauss), float(gauss))
        )
    if "torch" in states:
        torch.set_rng_state(states["torch"])
    if "cuda" in states and torch.cuda.is_available():
        cuda_states = list(states["cuda"])
        if len(cuda_states) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(cuda_states)
        else:
            log.warning("checkpoint has CUDA RNG states for %d devices, this run has %d: not restored",
                        len(cuda_states), torch.cuda.device_count())  # fmt: skip


class RandomStateCheckpoint(L.Callback):
    """Saves every RNG with each checkpoint and restores it on resume (Lightning's Trainer saves none).

    Captured when the checkpoint is written, so the resumed run continues from the exact RNG state the
    uninterrupted run had at that step (dropout masks, any random augmentation in the main process).
    """

    def state_dict(self) -> dict[str, Any]:
        return capture_rng_states()

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        restore_rng_states(state_dict)

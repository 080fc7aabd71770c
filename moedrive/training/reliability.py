"""What keeps a training run exact and its files sound through kills, preemptions, full disks and divergence.

* **Exact resume.** The train loader is a :class:`ResumableDataLoader` over a :class:`ResumableSampler`: the
  shuffle of epoch ``e`` is a pure function of ``(seed, e)`` (torch's ``DistributedSampler`` scheme, which also
  shards it under DDP), and the loader implements Lightning's ``state_dict``/``load_state_dict`` protocol, so
  Lightning stores its position in ``checkpoint["loops"]["fit_loop"]["state_dict"]["combined_loader"]`` and a
  mid-epoch resume continues with the very next batch. :class:`RandomStateCheckpoint` stores every RNG (Python,
  NumPy, torch CPU and CUDA) in ``checkpoint["callbacks"]``. Lightning itself stores weights, optimiser,
  scheduler and loop counters. Together: a run killed at any step and re-run ends with the same weights.
* **Preemption.** :class:`PreemptionCheckpoint` turns SIGTERM / SIGUSR1 / SIGUSR2 into a ``last.ckpt`` at the
  current step (at the next batch boundary) and a :class:`Preempted` error, which the CLI turns into exit status
  ``128 + signal`` (143 for SIGTERM). Under submitit it then hands over to submitit's own handler (requeue).
* **Safe checkpoint files.** :class:`AtomicCheckpointIO` writes every checkpoint to a temporary file in its own
  folder, fsyncs and renames it; before replacing ``last.ckpt`` it keeps the previous one as ``last-prev.ckpt``;
  it refuses to write weights that are not finite. :func:`resume_checkpoint` picks the newest intact checkpoint.
* **Divergence.** :class:`DivergenceGuard` stops at the first non-finite loss, before its backward pass, with
  :class:`Diverged` naming the step and the loss terms; no checkpoint is written at that step.
"""

from __future__ import annotations

import atexit
import contextlib
import copy
import logging
import os
import random
import shutil
import signal
import threading
import weakref
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from lightning.fabric.plugins import TorchCheckpointIO
from torch.utils.data import DataLoader, Dataset
from torch.utils.data.distributed import DistributedSampler

from moedrive.checkpoints import CheckpointError, add_content_hash, content_problem, load_torch_file
from moedrive.runs import (
    FileWriteError,
    RunError,
    atomic_open,
    mark_handed_over,
    remove_stale_temp_files,
    temp_path_for,
)

log = logging.getLogger("moedrive")

LAST = "last.ckpt"
LAST_PREV = "last-prev.ckpt"
BEST = "best.ckpt"
#: Keys a checkpoint needs for ``fit`` to resume from it (weights alone suffice for test/validate/predict).
RESUME_KEYS = ("state_dict", "loops", "optimizer_states", "global_step", "epoch")


class Diverged(RunError):
    """A non-finite loss, validation figure or weight: training stops, exit status 1."""


class Preempted(RunError):
    """A preemption signal arrived; a resumable ``last.ckpt`` was written at the current step."""

    def __init__(self, message: str, signum: int) -> None:
        super().__init__(message)
        self.signum = signum
        self.exit_code = 128 + int(signum)


class CheckpointWriteError(FileWriteError):
    """A checkpoint could not be written (full disk, quota, I/O error); the previous file is kept."""


class DamagedCheckpoint(RunError):
    """A checkpoint file that cannot be read (truncated, not a checkpoint) or holds non-finite weights."""


# -- data order ------------------------------------------------------------------------------------------------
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


class StopsWorkersAtExit(DataLoader):
    """A ``DataLoader`` whose worker processes are shut down when the interpreter exits (see
    :func:`_stop_live_workers`), whoever still holds its iterator."""

    def _get_iterator(self):  # type: ignore[override]
        global _EXIT_HOOK
        iterator = super()._get_iterator()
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


# -- divergence -------------------------------------------------------------------------------------------------
def _nonfinite_terms(metrics: Mapping[str, Any], prefix: str) -> dict[str, float]:
    bad = {}
    for key, value in metrics.items():
        if not key.startswith(prefix):
            continue
        number = float(value.detach().float().cpu()) if isinstance(value, torch.Tensor) else value
        if isinstance(number, float) and not np.isfinite(number):
            bad[key] = number
    return bad


def _where(trainer: L.Trainer) -> str:
    batch = int(trainer.fit_loop.epoch_loop.batch_progress.current.ready) - 1
    return f"step {int(trainer.global_step)} (epoch {int(trainer.current_epoch)}, batch {max(batch, 0)})"


def last_checkpoint_note(trainer: L.Trainer) -> str:
    """Which checkpoint is left to resume from (the step-wise or epoch-end ``last.ckpt``, else any)."""
    paths = []
    for cb in trainer.checkpoint_callbacks:
        if getattr(cb, "dirpath", None):
            paths.append(Path(cb.dirpath) / LAST)
        paths += [
            Path(p) for p in (getattr(cb, "last_model_path", ""), getattr(cb, "best_model_path", "")) if p
        ]
    existing = [p for p in paths if p.is_file()]
    if not existing:
        return "no checkpoint was written"
    return f"no checkpoint was written at this step; the last one is {existing[0]}"


class DivergenceGuard(L.Callback):
    """Stops training at the first non-finite loss, before its backward pass, naming the step and the terms.

    Checked in ``on_before_backward``: the weights are still those of the previous (finite) step and no
    checkpoint of this step exists. The per-term losses (``train/traj``, ``train/feature``, ...) the module
    logged for this step name the culprit. A non-finite validation figure (``val/...``) also stops training,
    before the checkpoint callbacks of that validation run, so it never becomes ``best.ckpt`` or ``last.ckpt``.
    """

    def on_before_backward(
        self, trainer: L.Trainer, pl_module: L.LightningModule, loss: torch.Tensor
    ) -> None:
        bad = not bool(torch.isfinite(loss.detach()).all())
        if not trainer.strategy.reduce_boolean_decision(bad, all=False):
            return
        terms = _nonfinite_terms(trainer.callback_metrics, "train/")
        named = ", ".join(f"{k}={v}" for k, v in sorted(terms.items())) or f"loss={float(loss.detach())}"
        raise Diverged(
            f"training diverged: non-finite loss at {_where(trainer)}: {named}; {last_checkpoint_note(trainer)}. "
            f"Lower optimizer.lr or set trainer.gradient_clip_val"
        )

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.sanity_checking or trainer.state.fn != "fit":
            return
        terms = _nonfinite_terms(trainer.callback_metrics, "val/")
        if terms:
            named = ", ".join(f"{k}={v}" for k, v in sorted(terms.items()))
            raise Diverged(
                f"training diverged: non-finite validation figure at {_where(trainer)}: {named}; "
                f"{last_checkpoint_note(trainer)}"
            )


# -- preemption -------------------------------------------------------------------------------------------------
PREEMPTION_SIGNALS: tuple[int, ...] = (signal.SIGTERM, signal.SIGUSR1, signal.SIGUSR2)
#: Ctrl-C: the same save-and-stop as a scheduler's signal, exit status 130; a second Ctrl-C stops at once.
INTERRUPT_SIGNALS: tuple[int, ...] = (signal.SIGINT,)


class Interrupted(Preempted):
    """Ctrl-C (SIGINT) during ``fit``: a resumable ``last.ckpt`` was written (exit status 130), or, before
    training started or at a second Ctrl-C, the run stopped at once."""


def _handler_module(handler: Any) -> str:
    """The module a signal handler comes from (a bound method: its object's class's module)."""
    owner = getattr(handler, "__self__", None)
    return str(type(owner).__module__ if owner is not None else getattr(handler, "__module__", "") or "")


class PreemptionCheckpoint(L.Callback):
    """SIGTERM / SIGUSR1 / SIGUSR2 / Ctrl-C -> ``last.ckpt`` at the current step, then :class:`Preempted`
    (exit status 128 + signal: 143 for SIGTERM, 130 for Ctrl-C, as :class:`Interrupted`).

    The handler only records the signal; the checkpoint is written at the next batch end (or epoch end), a
    point where Lightning's loop state is consistent and the resumed run continues exactly. A signal during
    validation is acted on after it: at the epoch's end, once the checkpoint callbacks have decided
    ``best.ckpt`` (they are run first), so the saved ``last.ckpt`` never skips a validation or a best-checkpoint
    decision. Under DDP the ranks agree on the flag every batch (any rank signalled -> all stop). When the
    previous handler of the signal belongs to submitit (``moedrive fit -m +launcher=slurm``), it is called after
    the checkpoint, so submitit requeues the job; the requeued job runs the same command, which resumes from
    ``last.ckpt``. Under plain SLURM (``sbatch --signal=USR1@120 --requeue``) the job is requeued with
    ``scontrol requeue``.

    Ctrl-C is handled from ``setup`` on (checkpoint loading, the sanity check; Lightning installs no SIGINT
    handler of its own): before the first training batch there is nothing to save and the run stops at once, as
    it does on a second Ctrl-C. A process
    started with SIGINT ignored (``nohup``, a background job) keeps ignoring it.
    """

    def __init__(
        self,
        last_path: str | Path,
        signals: tuple[int, ...] = PREEMPTION_SIGNALS,
        interrupt_signals: tuple[int, ...] = INTERRUPT_SIGNALS,
    ) -> None:
        self.last_path = Path(last_path)
        self.signals = signals
        self.interrupt_signals = interrupt_signals
        self.received: int | None = None
        self._previous: dict[int, Any] = {}
        self._original: dict[int, Any] = {}  # the handlers before ours, kept after ours are restored
        self._phase = "idle"  # "setup" (fit begun, no training batch yet), "training", "idle" (fit over)
        self._trainer: L.Trainer | None = None

    def _interrupt_now(self, why: str) -> Interrupted:
        self._restore_handlers()
        note = (
            last_checkpoint_note(self._trainer) if self._trainer is not None else "no checkpoint was written"
        )
        note = note.replace(
            "no checkpoint was written at this step; the last one is", "the last checkpoint is"
        )
        return Interrupted(f"Ctrl-C (SIGINT) received {why}: stopped without saving; {note}", signal.SIGINT)

    def _handle(self, signum: int, frame: Any) -> None:
        if self._phase == "idle":  # called after the fit (Lightning's teardown re-installs a handler it saw)
            original = self._original.get(signum, signal.SIG_DFL)
            if callable(original):
                return original(signum, frame)
            if original == signal.SIG_IGN:
                return None
            if signum == signal.SIGINT:
                raise KeyboardInterrupt
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)
            return None
        if signum in self.interrupt_signals:
            if self._phase != "training":
                raise self._interrupt_now("before training started")
            if self.received in self.interrupt_signals:
                raise self._interrupt_now("twice")
        if self.received is None:
            self.received = signum
            again = " (Ctrl-C again to stop at once)" if signum in self.interrupt_signals else ""
            log.warning(
                "received %s: saving a checkpoint at the end of this batch%s",
                signal.Signals(signum).name,
                again,
            )

    def _install(self, signals: tuple[int, ...]) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        for signum in signals:
            if signum in self._previous:
                continue
            if signum in self.interrupt_signals and signal.getsignal(signum) == signal.SIG_IGN:
                continue  # started with Ctrl-C ignored (nohup, a background job): keep it so
            with contextlib.suppress(ValueError, OSError):
                self._previous[signum] = signal.signal(signum, self._handle)
                self._original.setdefault(signum, self._previous[signum])

    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        if stage == "fit":
            self._trainer = trainer
            self._phase = "setup"
            self._install(self.interrupt_signals)

    def on_fit_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        # Lightning notes every signal handler next (register_signal_handlers) and puts those back when the fit
        # ends, after the callbacks' teardown: it must note the process's own, not ours
        self._restore_handlers()

    def on_sanity_check_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._install(self.interrupt_signals)

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        # after Lightning registered its own handlers (Trainer._run), so ours take precedence; a SIGTERM that
        # Lightning's handler caught before (during setup or the sanity check) counts as ours
        self._trainer = trainer
        self._phase = "training"
        if getattr(trainer, "received_sigterm", False) and self.received is None:
            self.received = signal.SIGTERM
        self._install(self.signals + self.interrupt_signals)

    def _restore_handlers(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        for signum, handler in self._previous.items():
            with contextlib.suppress(ValueError, OSError, TypeError):
                signal.signal(signum, handler if handler is not None else signal.SIG_DFL)
        self._previous = {}

    def teardown(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        self._restore_handlers()
        self._phase = "idle"

    def on_exception(
        self, trainer: L.Trainer, pl_module: L.LightningModule, exception: BaseException
    ) -> None:
        self._restore_handlers()  # Lightning skips the teardown hooks when the fit ends with an exception
        self._phase = "idle"

    def _stop_requested(self, trainer: L.Trainer) -> bool:
        if getattr(trainer, "received_sigterm", False) and self.received is None:
            self.received = signal.SIGTERM  # Lightning's own handler (e.g. re-installed by other code)
        return bool(trainer.strategy.reduce_boolean_decision(self.received is not None, all=False))

    def _stop(self, trainer: L.Trainer) -> None:
        signum = self.received or signal.SIGTERM
        trainer.save_checkpoint(self.last_path)
        name = "Ctrl-C (SIGINT)" if signum in self.interrupt_signals else signal.Signals(signum).name
        message = (
            f"{name} received: saved {self.last_path} at step {int(trainer.global_step)} "
            f"(epoch {int(trainer.current_epoch)}); re-run the same command to resume"
        )
        previous = self._previous.get(signum)
        self._restore_handlers()
        if signum in self.interrupt_signals:
            raise Interrupted(message, signum)
        if callable(previous) and _handler_module(previous).startswith("submitit"):
            log.warning("%s; handing over to submitit (requeue)", message)
            mark_handed_over()
            previous(signum, None)  # submitit: checkpoint the job description, requeue, sys.exit(-1)
        if signum == signal.SIGUSR1 and os.environ.get("SLURM_JOB_ID") and shutil.which("scontrol"):
            requeue_slurm_job()
        raise Preempted(message, signum)

    def on_train_batch_end(self, trainer: L.Trainer, *args: Any) -> None:
        if self._stop_requested(trainer):
            self._stop(trainer)

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not self._stop_requested(trainer):
            return
        # Lightning calls the checkpoint callbacks' epoch end after ours: run them first, so that this epoch's
        # validation is judged (best.ckpt) before the run stops
        for callback in trainer.checkpoint_callbacks:
            if callback is not self:
                callback.on_train_epoch_end(trainer, pl_module)
        self._stop(trainer)


# -- validation state -------------------------------------------------------------------------------------------
def _epoch_trained(trainer: L.Trainer) -> bool:
    """Whether every training batch of the current epoch has run and the epoch has not ended yet (its
    end-of-epoch validation comes next, or is under way)."""
    epochs = trainer.fit_loop.epoch_progress.current
    if not (epochs.ready == epochs.started and epochs.processed == epochs.started - 1):
        return False  # between epochs: ended (on_train_epoch_end on) or not begun (on_train_epoch_start)
    progress = trainer.fit_loop.epoch_loop.batch_progress
    total = trainer.num_training_batches
    return bool(progress.is_last_batch or (total != float("inf") and progress.current.processed >= total))


def _validation_due(trainer: L.Trainer) -> bool:
    """Whether this epoch ends with a validation (a validation loader with batches, ``check_val_every_n_epoch``)."""
    if not trainer.enable_validation:
        return False
    due = getattr(trainer.fit_loop.epoch_loop, "_should_check_val_epoch", None)
    return bool(due()) if callable(due) else True


def _progress(ready: int, started: int, processed: int, completed: int) -> dict[str, int]:
    return {"ready": ready, "started": started, "processed": processed, "completed": completed}


def rewind_to_validation_start(loops: dict[str, Any]) -> bool:
    """Turn the loop state of a checkpoint taken after an epoch's last training batch, before that epoch's
    validation ended, into Lightning's "restarted at the start of the validation" state: the resumed ``fit``
    runs the whole validation (and the best-checkpoint decision) first, then goes on with the next epoch.
    Returns whether the state was recognised and changed."""
    fit = loops.get("fit_loop") if isinstance(loops, dict) else None
    if not isinstance(fit, dict):
        return False
    batches = fit.get("epoch_loop.batch_progress")
    val = fit.get("epoch_loop.val_loop.batch_progress")
    if not isinstance(batches, dict) or not isinstance(val, dict):
        return False
    for part in ("total", "current"):  # the last batch's on_train_batch_end has run
        batches[part]["completed"] = batches[part]["processed"]
    done = int(val["total"]["completed"])
    val["total"] = _progress(
        done + 1, done + 1, done, done
    )  # a first validation batch under way: rerun it all
    val["current"] = _progress(1, 1, 0, 0)
    val["is_last_batch"] = False
    return True


class ValidationState(L.Callback):
    """Records in every checkpoint whether the epoch's validation (and the best-checkpoint decision) completed,
    and the figures of the last validation; a resume from a checkpoint taken between an epoch's last training
    batch and the end of its validation runs that validation first.

    Without it, Lightning resumes such a checkpoint (the step-wise ``last.ckpt`` of the epoch's last batch, then
    a kill during validation) past the validation: ``best.ckpt`` misses that epoch and ``metrics.json`` comes
    from a later validation. Restoring the last validation's figures lets a resumed run that has nothing left to
    train report exactly what the uninterrupted run reported (epoch and step included).
    """

    def __init__(self) -> None:
        self._trainer: L.Trainer | None = None
        self._validated_step: int | None = None  # global step of the last fit validation that ended
        self.resumed_pending: dict[str, Any] | None = None

    @property
    def state_key(self) -> str:
        return "ValidationState"

    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        self._trainer = trainer

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not trainer.sanity_checking and trainer.state.fn == "fit":
            self._validated_step = int(trainer.global_step)

    def validation_pending(self, trainer: L.Trainer) -> bool:
        if trainer.state.fn != "fit" or trainer.sanity_checking:
            return False
        if not _epoch_trained(trainer) or not _validation_due(trainer):
            return False
        return self._validated_step != int(trainer.global_step)

    def state_dict(self) -> dict[str, Any]:
        trainer = self._trainer
        if trainer is None:
            return {}
        module = trainer.lightning_module
        last = getattr(module, "last_metrics", {}).get("val") if module is not None else None
        return {
            "epoch": int(trainer.current_epoch),
            "global_step": int(trainer.global_step),
            "validation_pending": self.validation_pending(trainer),
            "last_validation": copy.deepcopy(last) if isinstance(last, dict) else None,
        }

    def on_load_checkpoint(
        self, trainer: L.Trainer, pl_module: L.LightningModule, checkpoint: dict[str, Any]
    ) -> None:
        state = (checkpoint.get("callbacks") or {}).get(self.state_key) or {}
        last = state.get("last_validation")
        if isinstance(last, dict) and isinstance(getattr(pl_module, "last_metrics", None), dict):
            pl_module.last_metrics["val"] = copy.deepcopy(last)
        if state.get("validation_pending") and rewind_to_validation_start(checkpoint.get("loops") or {}):
            self.resumed_pending = dict(state)
            log.warning(
                "the checkpoint was saved at step %s before epoch %s's validation ended: running that validation "
                "first",
                state.get("global_step"),
                state.get("epoch"),
            )

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        pass  # all of it is read in on_load_checkpoint (it needs the whole checkpoint)


def requeue_slurm_job() -> None:
    import subprocess

    job = os.environ.get("SLURM_JOB_ID", "")
    if os.environ.get("SLURM_ARRAY_JOB_ID"):
        job = f"{os.environ['SLURM_ARRAY_JOB_ID']}_{os.environ.get('SLURM_ARRAY_TASK_ID', '')}"
    if int(os.environ.get("SLURM_PROCID", "0")) != 0 or not job:
        return
    result = subprocess.call(["scontrol", "requeue", job])
    log.warning("scontrol requeue %s: %s", job, "done" if result == 0 else f"failed ({result})")


# -- checkpoint files -------------------------------------------------------------------------------------------
def nonfinite_weights(state_dict: Mapping[str, Any]) -> list[str]:
    """Names of floating-point tensors in ``state_dict`` holding a NaN or an infinity."""
    names = [k for k, v in state_dict.items() if isinstance(v, torch.Tensor) and v.is_floating_point()]
    if not names:
        return []
    flags = torch.stack([torch.isfinite(state_dict[k]).all().to("cpu") for k in names])
    return [k for k, ok in zip(names, flags.tolist()) if not ok]


def _zip_intact(path: Path) -> bool:
    """Cheap check: a torch zip checkpoint whose central directory (at the end of the file) is readable."""
    try:
        with zipfile.ZipFile(path) as archive:
            return bool(archive.namelist())
    except (OSError, zipfile.BadZipFile):
        return False


_DAMAGED: set[tuple[int, int, int, int]] = (
    set()
)  # files this process found damaged: (dev, inode, size, mtime)


def _identity(path: Path) -> tuple[int, int, int, int] | None:
    try:
        st = path.stat()
    except OSError:
        return None
    return (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)


def _note_damaged(path: Path) -> None:
    identity = _identity(path)
    if identity is not None:
        _DAMAGED.add(identity)


def _keep_previous(path: Path) -> None:
    """Keep the current ``last.ckpt`` as ``last-prev.ckpt`` (hard link, else copy) before it is replaced.

    Not a damaged one: a truncated file, or one that the resume found damaged (its tensors zeroed, say) -- the
    intact ``last-prev.ckpt`` it resumed from stays the fallback.
    """
    if not path.exists() or not _zip_intact(path) or _identity(path) in _DAMAGED:
        return
    prev = path.with_name(LAST_PREV)
    temp = temp_path_for(prev)
    temp.unlink()
    try:
        os.link(path, temp)
    except OSError:
        shutil.copy2(path, temp)
    os.replace(temp, prev)


class AtomicCheckpointIO(TorchCheckpointIO):
    """Lightning's torch checkpoint IO, written so that no crash leaves a truncated checkpoint behind.

    ``torch.save`` goes to a temporary file in the checkpoint's folder (same filesystem: the rename is atomic),
    which is fsynced and renamed over the target; ``last.ckpt``'s previous version is kept as
    ``last-prev.ckpt``. A failed write (``ENOSPC``...) removes the temporary file, leaves the previous checkpoint
    as it was and raises :class:`CheckpointWriteError`. Weights that are not finite are never written.
    """

    def save_checkpoint(
        self, checkpoint: dict[str, Any], path: str | Path, storage_options: Any | None = None
    ) -> None:
        if "://" in str(path):  # a remote filesystem: fsspec's own semantics
            return super().save_checkpoint(checkpoint, path, storage_options)
        path = Path(path)
        bad = nonfinite_weights(checkpoint.get("state_dict", {}))
        if bad:
            raise Diverged(
                f"refusing to write {path}: non-finite weights at step {checkpoint.get('global_step')} "
                f"({', '.join(bad[:3])}{' ...' if len(bad) > 3 else ''})"
            )
        add_content_hash(checkpoint)  # verified by every load (inspect_checkpoint, moedrive.inference)
        keep_previous = (lambda: _keep_previous(path)) if path.name == LAST else None
        with atomic_open(
            path, "checkpoint", before_commit=keep_previous, error=CheckpointWriteError
        ) as handle:
            torch.save(checkpoint, handle)

    def load_checkpoint(self, path: str | Path, *args: Any, **kwargs: Any) -> dict[str, Any]:
        """Lightning's load, refusing a checkpoint whose tensors do not match their content hash."""
        checkpoint = super().load_checkpoint(path, *args, **kwargs)
        problem = content_problem(checkpoint) if isinstance(checkpoint, dict) else None
        if problem:
            raise DamagedCheckpoint(f"checkpoint {path} is damaged: {problem}")
        return checkpoint


@dataclass(frozen=True)
class CheckpointInfo:
    path: Path
    global_step: int
    epoch: int


def inspect_checkpoint(path: str | Path, for_resume: bool = False) -> CheckpointInfo:
    """Read ``path`` (weights only) and check it; raises :class:`DamagedCheckpoint` with a one-line reason."""
    path = Path(path)
    try:
        checkpoint = load_torch_file(path, mmap=True)
    except FileNotFoundError:
        raise DamagedCheckpoint(f"checkpoint {path} does not exist") from None
    except CheckpointError as exc:  # unreadable (truncated, not a torch file) or refused (pickled code)
        size = path.stat().st_size if path.exists() else 0
        raise DamagedCheckpoint(f"checkpoint {path} is damaged ({size} bytes, {exc.reason[:160]})") from None
    if not isinstance(checkpoint, dict) or "state_dict" not in checkpoint:
        raise DamagedCheckpoint(f"{path} is not a Lightning checkpoint (no state_dict)")
    problem = content_problem(checkpoint)
    if problem:
        raise DamagedCheckpoint(f"checkpoint {path} is damaged: {problem}")
    missing = [k for k in RESUME_KEYS if k not in checkpoint] if for_resume else []
    if missing:
        raise DamagedCheckpoint(f"checkpoint {path} cannot resume training: it has no {', '.join(missing)}")
    bad = nonfinite_weights(checkpoint["state_dict"])
    if bad:
        raise DamagedCheckpoint(f"checkpoint {path} holds non-finite weights ({', '.join(bad[:3])})")
    return CheckpointInfo(path, int(checkpoint.get("global_step", -1)), int(checkpoint.get("epoch", -1)))


def resume_checkpoint(checkpoints: str | Path, first: str | Path | None = None) -> CheckpointInfo | None:
    """The checkpoint ``fit`` resumes from: ``first`` (default ``last.ckpt``) when intact, else the intact one
    with the highest step among ``last-prev.ckpt`` and ``best.ckpt``. A damaged file (truncated, its tensors
    not matching their content hash, non-finite weights) or a missing ``first`` is named in one warning line,
    and so is the checkpoint used instead. None when the folder has no checkpoint; :class:`DamagedCheckpoint`
    (one line) when it has checkpoints but none to resume from -- never a silent restart over them."""
    folder = Path(checkpoints)
    remove_stale_temp_files(folder)
    first = Path(first) if first is not None else folder / LAST
    fallbacks = [p for p in (folder / LAST_PREV, folder / BEST) if p != first and p.exists()]
    if not first.exists() and not fallbacks:
        others = sorted(p.name for p in folder.glob("*.ckpt")) if folder.is_dir() else []
        if others:
            raise DamagedCheckpoint(
                f"{folder} holds checkpoints ({', '.join(others[:4])}) but no {first.name}, {LAST_PREV} or {BEST} "
                f"to resume from; resume one with ckpt_path=..., or start over with resume=false"
            )
        return None
    problems: list[str] = []
    if first.exists():
        try:
            return inspect_checkpoint(first, for_resume=True)
        except DamagedCheckpoint as exc:
            problems.append(str(exc))
            _note_damaged(first)
            log.warning("%s", exc)
    else:
        problems.append(f"checkpoint {first} is missing")
        log.warning("checkpoint %s is missing", first)
    intact = []
    for path in fallbacks:
        try:
            intact.append(inspect_checkpoint(path, for_resume=True))
        except DamagedCheckpoint as exc:
            problems.append(str(exc))
            _note_damaged(path)
            log.warning("%s", exc)
    if not intact:
        raise DamagedCheckpoint(
            f"no intact checkpoint to resume from in {folder}: {'; '.join(problems)}. "
            f"Start over with resume=false (or move the folder away)"
        )
    chosen = max(intact, key=lambda info: info.global_step)
    log.warning("resuming from %s (step %d) instead", chosen.path, chosen.global_step)
    return chosen


def reliability_callbacks(last_path: str | Path) -> list[L.Callback]:
    """The callbacks every ``fit`` gets: RNG state in checkpoints, divergence guard, the validation state in
    checkpoints, preemption (and Ctrl-C) checkpoint."""
    return [RandomStateCheckpoint(), DivergenceGuard(), ValidationState(), PreemptionCheckpoint(last_path)]

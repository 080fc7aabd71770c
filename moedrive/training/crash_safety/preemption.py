"""Preemption: SIGTERM / SIGUSR1 / SIGUSR2 / Ctrl-C -> a resumable ``last.ckpt`` at the current step, then exit.

:class:`PreemptionCheckpoint` turns the signal into a ``last.ckpt`` at the next batch boundary and a
:class:`~moedrive.training.crash_safety.errors.Preempted` error, which the CLI turns into exit status
``128 + signal`` (143 for SIGTERM). Under submitit it then hands over to submitit's own handler (requeue).
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import signal
import threading
from pathlib import Path
from typing import Any

import lightning as L

from moedrive.run_folder import mark_handed_over
from moedrive.training.crash_safety.checkpoint_files import last_checkpoint_note
from moedrive.training.crash_safety.errors import Interrupted, Preempted

log = logging.getLogger("moedrive")

PREEMPTION_SIGNALS: tuple[int, ...] = (signal.SIGTERM, signal.SIGUSR1, signal.SIGUSR2)
#: Ctrl-C: the same save-and-stop as a scheduler's signal, exit status 130; a second Ctrl-C stops at once.
INTERRUPT_SIGNALS: tuple[int, ...] = (signal.SIGINT,)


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


def requeue_slurm_job() -> None:
    import subprocess

    job = os.environ.get("SLURM_JOB_ID", "")
    if os.environ.get("SLURM_ARRAY_JOB_ID"):
        job = f"{os.environ['SLURM_ARRAY_JOB_ID']}_{os.environ.get('SLURM_ARRAY_TASK_ID', '')}"
    if int(os.environ.get("SLURM_PROCID", "0")) != 0 or not job:
        return
    result = subprocess.call(["scontrol", "requeue", job])
    log.warning("scontrol requeue %s: %s", job, "done" if result == 0 else f"failed ({result})")

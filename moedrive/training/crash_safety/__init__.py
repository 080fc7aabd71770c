"""Crash safety: what keeps a training run exact and its files sound through kills, preemptions, full disks and
divergence (docs/crash_safety.md lists each fault, its guarantee and its test).

* **Exact resume** (:mod:`.data_order`): the train loader's order is a function of ``(seed, epoch)`` and its
  position is saved with the checkpoint; :class:`RandomStateCheckpoint` stores every RNG. Lightning itself
  stores weights, optimiser, scheduler and loop counters. Together: a run killed at any step and re-run ends
  with the same weights.
* **Preemption** (:mod:`.preemption`): :class:`PreemptionCheckpoint` turns SIGTERM / SIGUSR1 / SIGUSR2 / Ctrl-C
  into a ``last.ckpt`` at the current step and a :class:`Preempted` error (exit status ``128 + signal``).
* **Safe checkpoint files** (:mod:`.checkpoint_files`): :class:`AtomicCheckpointIO` writes atomically, keeps
  ``last-prev.ckpt`` and refuses non-finite weights; :func:`resume_checkpoint` picks the newest intact one.
* **Divergence** (:mod:`.divergence`): :class:`DivergenceGuard` stops at the first non-finite loss, before its
  backward pass, with :class:`Diverged` naming the step and the loss terms.
* **The end-of-epoch validation** (:mod:`.validation_state`): :class:`ValidationState` makes a resume from a
  checkpoint taken before an epoch's validation ended run that validation first.
"""

from __future__ import annotations

from pathlib import Path

import lightning as L

from moedrive.training.crash_safety.checkpoint_files import (
    BEST,
    LAST,
    LAST_PREV,
    RESUME_KEYS,
    AtomicCheckpointIO,
    CheckpointInfo,
    inspect_checkpoint,
    last_checkpoint_note,
    nonfinite_weights,
    resume_checkpoint,
)
from moedrive.training.crash_safety.data_order import (
    RandomStateCheckpoint,
    ResumableDataLoader,
    ResumableSampler,
    StopsWorkersAtExit,
    capture_rng_states,
    restore_rng_states,
)
from moedrive.training.crash_safety.divergence import DivergenceGuard
from moedrive.training.crash_safety.errors import (
    CheckpointWriteError,
    DamagedCheckpoint,
    Diverged,
    Interrupted,
    Preempted,
)
from moedrive.training.crash_safety.preemption import (
    INTERRUPT_SIGNALS,
    PREEMPTION_SIGNALS,
    PreemptionCheckpoint,
    requeue_slurm_job,
)
from moedrive.training.crash_safety.validation_state import ValidationState, rewind_to_validation_start

__all__ = [
    "BEST",
    "INTERRUPT_SIGNALS",
    "LAST",
    "LAST_PREV",
    "PREEMPTION_SIGNALS",
    "RESUME_KEYS",
    "AtomicCheckpointIO",
    "CheckpointInfo",
    "CheckpointWriteError",
    "DamagedCheckpoint",
    "Diverged",
    "DivergenceGuard",
    "Interrupted",
    "Preempted",
    "PreemptionCheckpoint",
    "RandomStateCheckpoint",
    "ResumableDataLoader",
    "ResumableSampler",
    "StopsWorkersAtExit",
    "ValidationState",
    "capture_rng_states",
    "crash_safety_callbacks",
    "inspect_checkpoint",
    "last_checkpoint_note",
    "nonfinite_weights",
    "requeue_slurm_job",
    "restore_rng_states",
    "resume_checkpoint",
    "rewind_to_validation_start",
]


def crash_safety_callbacks(last_path: str | Path) -> list[L.Callback]:
    """The callbacks every ``fit`` gets: RNG state in checkpoints, divergence guard, the validation state in
    checkpoints, preemption (and Ctrl-C) checkpoint."""
    return [RandomStateCheckpoint(), DivergenceGuard(), ValidationState(), PreemptionCheckpoint(last_path)]

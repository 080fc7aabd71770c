"""How a run stops when crash safety steps in: each error with its exit status (the CLI reads them)."""

from __future__ import annotations

from moedrive.runs import FileWriteError, RunError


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


class Interrupted(Preempted):
    """Ctrl-C (SIGINT) during ``fit``: a resumable ``last.ckpt`` was written (exit status 130), or, before
    training started or at a second Ctrl-C, the run stopped at once."""

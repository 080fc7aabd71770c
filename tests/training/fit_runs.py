"""Helpers for the reliability tests: a tiny deterministic fit, run as a user runs it, and its interruption.

One uninterrupted run (the baseline) is made once per session; interrupted runs of the same command must end
with exactly its figures. 128 samples in batches of 16: 8 steps per epoch, 2 epochs, ``last.ckpt`` every step.
"""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path
from typing import Any

import torch

from moedrive.pipeline import runner

STEPS_PER_EPOCH = 8
EPOCHS = 2
FIT = [
    "fit", "experiment=single_expert", "data=synthetic",
    "data.dataset.num_samples={train:128,val:32,test:32}", "data.batch_size=16",
    f"trainer.max_epochs={EPOCHS}", "checkpoint.every_n_train_steps=1", "trainer.deterministic=true",
    "trainer.enable_progress_bar=false",
]  # fmt: skip
#: Figures of metrics.json that must be equal (bit for bit) between an interrupted and an uninterrupted run.
RESULT_KEYS = ("l2", "l2_avg", "router_accuracy", "expert_utilization", "num_samples", "global_step", "epoch")


def fit_args(run_dir: Path, *extra: str) -> list[str]:
    return [*FIT, f"hydra.run.dir={run_dir}", *extra]


def results(run_dir: Path) -> dict[str, Any]:
    metrics = json.loads((Path(run_dir) / "metrics.json").read_text())
    return {k: metrics[k] for k in RESULT_KEYS}


def saved_step(path: Path) -> int:
    return int(torch.load(path, map_location="cpu", weights_only=True, mmap=True)["global_step"])


def load(path: Path) -> dict[str, Any]:
    return torch.load(path, map_location="cpu", weights_only=True, mmap=True)


def same_weights(a: Path, b: Path) -> bool:
    """Whether two checkpoints hold exactly the same weights (and the same step)."""
    x, y = load(a), load(b)
    return (
        x["global_step"] == y["global_step"]
        and x["state_dict"].keys() == y["state_dict"].keys()
        and all(torch.equal(x["state_dict"][k], y["state_dict"][k]) for k in x["state_dict"])
    )


def zero_tensor_bytes(path: Path) -> int:
    """Overwrite the bytes of every tensor in a torch zip checkpoint with zeros, in place: the zip structure (and
    so ``torch.load``) stays intact, as after a disk error inside the data. Returns the bytes zeroed."""
    import zipfile

    zeroed = 0
    with zipfile.ZipFile(path) as archive:
        members = [m for m in archive.infolist() if "/data/" in m.filename and not m.filename.endswith("/")]
    with open(path, "r+b") as handle:
        for member in members:
            handle.seek(member.header_offset + 26)
            name_len, extra_len = (int.from_bytes(handle.read(2), "little") for _ in range(2))
            handle.seek(member.header_offset + 30 + name_len + extra_len)
            handle.write(b"\0" * member.file_size)
            zeroed += member.file_size
    return zeroed


def start_fit(
    run_dir: Path, *extra: str, hold_at: int | None = None, hold_in_validation: int | None = None
) -> subprocess.Popen:
    """The fit of :func:`fit_args` in the background; with ``hold_at``, held at that step, with
    ``hold_in_validation``, held in that epoch's end-of-epoch validation (see ``interrupt``).

    Started with SIGINT at its default disposition, as from a terminal: a background job inherits it ignored.
    """
    if hold_at is not None:
        extra = (*extra, *hold_args(run_dir, hold_at))
    if hold_in_validation is not None:
        extra = (*extra, *hold_in_validation_args(run_dir, hold_in_validation))
    log = open(Path(str(run_dir) + ".log"), "w")  # noqa: SIM115 - closed with the process
    return runner.start(
        *fit_args(run_dir, *extra), env={"HYDRA_FULL_ERROR": "1"}, stdout=log, stderr=subprocess.STDOUT,
        text=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )  # fmt: skip


def _marker(run_dir: Path, step: int) -> Path:
    return Path(f"{run_dir}.held-{step}")


def hold_args(run_dir: Path, step: int) -> list[str]:
    """Overrides adding :class:`moedrive.testing.HoldAtStep` (``callbacks`` are result-neutral: resume works)."""
    marker = _marker(run_dir, step)
    marker.unlink(missing_ok=True)
    return [
        "+callbacks.hold._target_=moedrive.testing.HoldAtStep", f"+callbacks.hold.step={step}",
        f"+callbacks.hold.marker={marker}",
    ]  # fmt: skip


def _validation_marker(run_dir: Path, epoch: int) -> Path:
    return Path(f"{run_dir}.held-validation-{epoch}")


def hold_in_validation_args(run_dir: Path, epoch: int) -> list[str]:
    """Overrides adding :class:`moedrive.testing.HoldInValidation` at epoch ``epoch``'s validation."""
    marker = _validation_marker(run_dir, epoch)
    marker.unlink(missing_ok=True)
    return [
        "+callbacks.hold._target_=moedrive.testing.HoldInValidation", f"+callbacks.hold.epoch={epoch}",
        f"+callbacks.hold.marker={marker}",
    ]  # fmt: skip


def interrupt_validation(proc: subprocess.Popen, run_dir: Path, epoch: int, sig: int = signal.SIGKILL) -> int:
    """Send ``sig`` to a fit started with ``hold_in_validation=epoch`` once that validation holds it."""
    return _signal_when(proc, run_dir, _validation_marker(run_dir, epoch), f"epoch {epoch}'s validation", sig)


def _signal_when(proc: subprocess.Popen, run_dir: Path, marker: Path, what: str, sig: int) -> int:
    deadline = time.time() + 600
    while time.time() < deadline and proc.poll() is None and not marker.exists():
        time.sleep(0.02)
    assert proc.poll() is None and marker.exists(), (
        f"the fit did not reach {what}: {Path(str(run_dir) + '.log').read_text()}"
    )
    proc.send_signal(sig)
    return proc.wait(timeout=300)


def interrupt(proc: subprocess.Popen, run_dir: Path, step: int, sig: int = signal.SIGKILL) -> int:
    """Send ``sig`` to a fit started with ``hold_at=step`` once it is held there; returns the exit code.

    A held fit has written everything up to ``step`` and runs nothing more until signalled, so the interrupted
    state does not depend on how fast the machine is (polling ``last.ckpt`` instead lost that race under load).
    """
    return _signal_when(proc, run_dir, _marker(run_dir, step), f"step {step}", sig)

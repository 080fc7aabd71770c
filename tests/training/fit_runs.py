"""Helpers for the reliability tests: a tiny deterministic fit, run as a user runs it, and its interruption.

One uninterrupted run (the baseline) is made once per session; interrupted runs of the same command must end
with exactly its figures. 128 samples in batches of 16: 8 steps per epoch, 2 epochs, ``last.ckpt`` every step.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import torch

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


def start_fit(run_dir: Path, *extra: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "HYDRA_FULL_ERROR": "1"}
    cmd = [sys.executable, "-m", "moedrive.cli.main", *fit_args(run_dir, *extra)]
    log = open(Path(str(run_dir) + ".log"), "w")  # noqa: SIM115 - closed with the process
    return subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, text=True)


def interrupt_when(
    proc: subprocess.Popen, run_dir: Path, at_least: int, sig: int = signal.SIGKILL, also: str | None = None
) -> int:
    """Send ``sig`` once ``last.ckpt`` holds step >= ``at_least`` (and ``also`` exists); returns the exit code."""
    last = run_dir / "checkpoints" / "last.ckpt"
    deadline = time.time() + 600
    while time.time() < deadline and proc.poll() is None:
        if last.exists() and (also is None or (run_dir / also).exists()):
            try:
                if saved_step(last) >= at_least:
                    break
            except Exception:  # noqa: BLE001 - replaced while reading; try again
                pass
        time.sleep(0.02)
    assert proc.poll() is None, (
        f"the fit ended before step {at_least}: {Path(str(run_dir) + '.log').read_text()}"
    )
    proc.send_signal(sig)
    return proc.wait(timeout=300)

"""Helpers for tests of moedrive and of plugins: tiny policy configs, random batches, a CLI runner, and a
callback that holds a training process at a chosen step so a test can interrupt it there deterministically."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import lightning as L
import torch

TINY_IMAGE = {"name": "timm", "backbone": "test_resnet", "num_features": 64}
MEASUREMENT = {"name": "tcp_measurement"}


def tiny_model(router: dict[str, Any], experts: str | dict[str, Any] = "gru", **extra: Any) -> dict[str, Any]:
    """A small DrivingPolicy config (test_resnet backbone) for fast tests."""
    experts_node = {"name": experts} if isinstance(experts, str) else experts
    return {
        "image_encoder": dict(TINY_IMAGE),
        "measurement_encoder": dict(MEASUREMENT),
        "router": router,
        "experts": experts_node,
        **extra,
    }


def random_batch(batch_size: int = 4, height: int = 32, width: int = 64, teacher: bool = True, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    batch = {
        "image": torch.randint(0, 256, (batch_size, 3, height, width), dtype=torch.uint8, generator=g),
        "speed": torch.rand(batch_size, generator=g) * 8,
        "target_point": torch.randn(batch_size, 2, generator=g) * 5,
        "command": torch.eye(6)[torch.randint(0, 6, (batch_size,), generator=g)],
        "waypoints": torch.randn(batch_size, 4, 2, generator=g),
        "scenario": torch.randint(0, 5, (batch_size,), generator=g),
    }
    batch["scenario_multi"] = torch.nn.functional.one_hot(batch["scenario"], 5).bool()
    if teacher:
        batch["teacher_feature"] = torch.rand(batch_size, 1536, generator=g)
        batch["teacher_value"] = torch.rand(batch_size, 1, generator=g)
    return batch


# Small synthetic data for CLI runs (the defaults are 2000/400/400 samples).
SMALL_DATA = "data.dataset.num_samples={train:256,val:64,test:64}"
QUIET = ["trainer.enable_progress_bar=false", "trainer.log_every_n_steps=1"]


def run_moedrive(
    *args: str, cwd: Path | str | None = None, timeout: float = 600, check: bool = True, **popen: Any
):
    """Run the installed ``moedrive`` command in a subprocess (as a user would)."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "HYDRA_FULL_ERROR": "1"}
    cmd = [sys.executable, "-m", "moedrive.cli.main", *args]
    result = subprocess.run(
        cmd, cwd=cwd or os.getcwd(), env=env, capture_output=True, text=True, timeout=timeout, **popen
    )
    if check and result.returncode != 0:
        raise AssertionError(
            f"moedrive {' '.join(args)} failed ({result.returncode}):\n{result.stdout}\n{result.stderr}"
        )
    return result


def read_metrics(run_dir: Path) -> dict[str, Any]:
    return json.loads((Path(run_dir) / "metrics.json").read_text())


class HoldAtStep(L.Callback):
    """Holds ``fit`` at the start of the batch where ``global_step == step``, once, after touching ``marker``.

    By then everything of the steps before is on disk (``last.ckpt`` of step ``step``, and the epoch-end
    checkpoints when ``step`` ends an epoch), so a test that waits for ``marker`` and then signals the process
    interrupts it at exactly that step, however loaded the machine is. The hold ends when a preemption signal
    was received (the batch then runs and the preemption checkpoint holds step ``step + 1``) or after
    ``timeout_s``. Add it from the command line: ``+callbacks.hold._target_=moedrive.testing.HoldAtStep
    +callbacks.hold.step=8 +callbacks.hold.marker=/tmp/held``.
    """

    def __init__(self, step: int, marker: str | Path, timeout_s: float = 300.0) -> None:
        self.step, self.marker, self.timeout_s = int(step), Path(marker), float(timeout_s)
        self.held = False

    def on_train_batch_start(
        self, trainer: L.Trainer, pl_module: L.LightningModule, batch: Any, idx: int
    ) -> None:
        if self.held or trainer.global_step != self.step:
            return
        self.held = True
        self.marker.write_text(str(self.step))
        from moedrive.training.crash_safety import PreemptionCheckpoint

        preemption = [cb for cb in trainer.callbacks if isinstance(cb, PreemptionCheckpoint)]
        deadline = time.monotonic() + self.timeout_s
        while time.monotonic() < deadline and not any(cb.received is not None for cb in preemption):
            time.sleep(0.01)


class HoldInValidation(L.Callback):
    """Holds ``fit`` at the start of the first validation batch of epoch ``epoch`` (not the sanity check), once,
    after touching ``marker``: the end-of-epoch validation is under way, and every checkpoint of the epoch's
    training (the step-wise ``last.ckpt`` of its last batch) is on disk.

    As :class:`HoldAtStep`, a test waits for ``marker`` and then signals the process, which is at exactly that
    point however loaded the machine is. The hold ends when a preemption signal was received (the validation
    then runs to its end) or after ``timeout_s``. From the command line:
    ``+callbacks.hold._target_=moedrive.testing.HoldInValidation +callbacks.hold.epoch=1
    +callbacks.hold.marker=/tmp/held``.
    """

    def __init__(self, epoch: int, marker: str | Path, timeout_s: float = 300.0) -> None:
        self.epoch, self.marker, self.timeout_s = int(epoch), Path(marker), float(timeout_s)
        self.held = False

    def on_validation_batch_start(
        self, trainer: L.Trainer, pl_module: L.LightningModule, batch: Any, idx: int, dataloader_idx: int = 0
    ) -> None:
        if self.held or trainer.sanity_checking or trainer.current_epoch != self.epoch:
            return
        if trainer.state.fn != "fit":
            return
        self.held = True
        self.marker.write_text(str(self.epoch))
        from moedrive.training.crash_safety import PreemptionCheckpoint

        preemption = [cb for cb in trainer.callbacks if isinstance(cb, PreemptionCheckpoint)]
        deadline = time.monotonic() + self.timeout_s
        while time.monotonic() < deadline and not any(cb.received is not None for cb in preemption):
            time.sleep(0.01)

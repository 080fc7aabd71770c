"""Helpers for tests of moedrive and of plugins: tiny policy configs, random batches, a CLI runner (in a
subprocess, and in this process), a callback that holds a training process at a chosen step so a test can
interrupt it there deterministically, and a folder made once per test run however many workers run it."""

from __future__ import annotations

import fcntl
import io
import json
import logging
import os
import shutil
import subprocess
import sys
import time
import traceback
from collections.abc import Callable
from contextlib import redirect_stderr, redirect_stdout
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


QUIET = ["trainer.enable_progress_bar=false", "trainer.log_every_n_steps=1"]


def once_per_run(tmp_path_factory: Any, name: str, produce: Callable[[Path], None]) -> Path:
    """The folder ``name`` that ``produce(folder)`` fills once per pytest run, shared by every worker.

    Under pytest-xdist each worker has its own session, so a session fixture runs once per worker: twice on two
    workers, and at the same time. For work that must not run twice at once (``python -m build`` writes into
    the source tree), the workers share the run's temp folder and the first one to take the lock produces it;
    a ``produce`` that raised leaves no folder marked done, so the next worker tries again (and fails the same
    way, naming the error in its own tests).
    """
    base = Path(tmp_path_factory.getbasetemp())
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent  # <run>/popen-gw0 -> <run>: the folder every worker of this run shares
    folder, done = base / name, base / f"{name}.done"
    with open(base / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        if not done.exists():
            if folder.exists():
                shutil.rmtree(folder)
            folder.mkdir(parents=True)
            produce(folder)
            done.touch()
    return folder


def run_moedrive(
    *args: str, cwd: Path | str | None = None, timeout: float = 600, check: bool = True, **popen: Any
):
    """Run the installed ``moedrive`` command in a subprocess (as a user would), through the package's one
    runner (:mod:`moedrive.pipeline.runner`), with Hydra's full errors."""
    from moedrive.pipeline import runner

    result = runner.run(
        *args, env={"HYDRA_FULL_ERROR": "1"}, cwd=cwd or os.getcwd(), capture=True, timeout=timeout, **popen
    )
    if check and result.returncode != 0:
        raise AssertionError(
            f"moedrive {' '.join(args)} failed ({result.returncode}):\n{result.stdout}\n{result.stderr}"
        )
    return result


def moedrive_in_process(
    *args: str, cwd: Path | str | None = None, check: bool = True
) -> subprocess.CompletedProcess:
    """``moedrive ARGS`` run by ``moedrive.cli.main.main`` in this process, with what :func:`run_moedrive` gives
    (exit status, stdout, stderr) but without a new interpreter importing torch, Lightning and Hydra again.

    For commands whose subprocess is not the point (fits, evaluations, help): the exit status is what ``main``
    returns (or a ``SystemExit`` carries; an uncaught exception is status 1 with its traceback in stderr, as in
    a subprocess). Environment as :func:`run_moedrive` sets it (``HYDRA_FULL_ERROR=1``); the working directory,
    ``sys.argv``, the root logger's handlers and level are restored afterwards. Lines written by a logging
    handler created before the call (Lightning's own) are not in stdout/stderr, and nothing a child process
    writes is.
    """
    from moedrive.cli.main import main

    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    full_error = os.environ.get("HYDRA_FULL_ERROR")
    saved_cwd, saved_argv = os.getcwd(), sys.argv
    out, err = io.StringIO(), io.StringIO()
    try:
        os.environ["HYDRA_FULL_ERROR"] = "1"
        if cwd is not None:
            os.chdir(cwd)
        sys.argv = [sys.argv[0]]
        with redirect_stdout(out), redirect_stderr(err):
            try:
                status = main(list(args))
            except SystemExit as exc:
                code = exc.code
                status = code if isinstance(code, int) else (0 if code is None else 1)
                if code is not None and not isinstance(code, int):
                    print(code, file=sys.stderr)
            except Exception:
                traceback.print_exc()
                status = 1
    finally:
        os.chdir(saved_cwd)
        sys.argv = saved_argv
        if full_error is None:
            os.environ.pop("HYDRA_FULL_ERROR", None)
        else:
            os.environ["HYDRA_FULL_ERROR"] = full_error
        for handler in set(root.handlers) - set(handlers):  # a Hydra job's logging, onto the streams above
            root.removeHandler(handler)
            handler.close()
        for handler in handlers:  # logging.config.dictConfig drops the root's handlers: put them back
            if handler not in root.handlers:
                root.addHandler(handler)
        root.setLevel(level)
    result = subprocess.CompletedProcess(
        ["moedrive", *args], int(status or 0), out.getvalue(), err.getvalue()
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


class FollowTarget:
    """A stateless, image-free test policy of the observation alone: head for the target point at 9 m/s, blind
    to traffic (it reaches some goals and runs into the obstacles of other routes). ``act_batch`` records each
    call's ``(frames, pad_to)`` in ``calls``."""

    needs_image = False
    name = "follow"

    def __init__(self) -> None:
        self.calls: list[tuple[int, int | None]] = []

    def reset(self) -> None:
        pass

    def act(self, obs: Any) -> tuple[Any, dict[str, str]]:
        import numpy as np

        direction = np.asarray(obs.target_point) / max(float(np.linalg.norm(obs.target_point)), 1e-6)
        return (np.arange(1, 5)[:, None] * 4.5 * direction[None]).astype(np.float32), {"expert": "global"}

    def act_batch(self, observations: list[Any], pad_to: int | None = None) -> list[Any]:
        self.calls.append((len(observations), pad_to))
        return [self.act(o) for o in observations]

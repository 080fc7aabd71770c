"""Interruptions at the end-of-epoch validation, Ctrl-C, and a full disk during a fit.

A kill during the validation that follows the step-wise ``last.ckpt`` of an epoch's last batch used to resume
past that validation (``best.ckpt`` missed the epoch); a signal during it stopped before the best-checkpoint
decision. Both now end with the ``best.ckpt`` and ``metrics.json`` of an uninterrupted run.
"""

from __future__ import annotations

import errno
import io
import json
import os
import signal

import lightning as L
import pytest
import torch
from fit_runs import (
    EPOCHS,
    STEPS_PER_EPOCH,
    fit_args,
    interrupt,
    interrupt_validation,
    load,
    results,
    same_weights,
    saved_step,
    start_fit,
    zero_tensor_bytes,
)
from lightning.pytorch.callbacks import ModelCheckpoint
from torch.utils.data import DataLoader, TensorDataset

import moedrive.run_folder as run_folder
import moedrive.runs as runs
from moedrive.testing import moedrive_in_process
from moedrive.training.crash_safety import AtomicCheckpointIO, Interrupted, crash_safety_callbacks

FINAL_STEP = EPOCHS * STEPS_PER_EPOCH


def outcomes(run) -> list[str]:
    return [a["outcome"] for a in json.loads((run / "attempts.json").read_text())]


@pytest.mark.slow
def test_kill9_during_the_final_validation_after_the_last_batchs_checkpoint_resumes_into_it(
    baseline, tmp_path
):
    run = tmp_path / "run"
    checkpoints = run / "checkpoints"
    base_best = baseline["dir"] / "checkpoints" / "best.ckpt"
    assert (
        saved_step(base_best) == FINAL_STEP
    )  # epoch 1 beats epoch 0: a skipped validation shows in best.ckpt
    final = EPOCHS - 1
    rc = interrupt_validation(start_fit(run, hold_in_validation=final), run, final, signal.SIGKILL)
    assert rc == -signal.SIGKILL
    last = load(checkpoints / "last.ckpt")  # the step-wise checkpoint of the epoch's last batch
    assert last["global_step"] == FINAL_STEP and last["callbacks"]["ValidationState"]["validation_pending"]
    assert saved_step(checkpoints / "best.ckpt") == STEPS_PER_EPOCH and not (run / "metrics.json").exists()

    resumed = moedrive_in_process(*fit_args(run))  # the re-run command (the kill above was a real process)
    log = resumed.stdout + resumed.stderr
    assert (
        f"the checkpoint was saved at step {FINAL_STEP} before epoch {final}'s validation ended: "
        f"running that validation first" in log
    )
    assert results(run) == baseline["results"]  # epoch 1, step 16, the same figures bit for bit
    assert same_weights(checkpoints / "best.ckpt", base_best)
    assert not load(checkpoints / "last.ckpt")["callbacks"]["ValidationState"]["validation_pending"]
    assert outcomes(run) == ["killed", "finished"]


@pytest.mark.slow
def test_sigterm_during_the_final_validation_saves_after_it_then_a_zeroed_last_falls_back(baseline, tmp_path):
    run = tmp_path / "run"
    checkpoints = run / "checkpoints"
    final = EPOCHS - 1
    rc = interrupt_validation(start_fit(run, hold_in_validation=final), run, final, signal.SIGTERM)
    log = (tmp_path / "run.log").read_text()
    assert rc == 143
    last_path = checkpoints / "last.ckpt"
    errors = [line for line in log.splitlines() if line.startswith("moedrive: error:")]
    assert errors == [
        f"moedrive: error: SIGTERM received: saved {last_path} at step {FINAL_STEP} (epoch {final}); "
        f"re-run the same command to resume"
    ]
    # the validation ran to its end and best.ckpt was decided before the run stopped
    assert same_weights(checkpoints / "best.ckpt", baseline["dir"] / "checkpoints" / "best.ckpt")
    state = load(last_path)["callbacks"]["ValidationState"]
    assert (
        not state["validation_pending"]
        and state["last_validation"]["l2_avg"] == baseline["results"]["l2_avg"]
    )

    # the saved last.ckpt then loses its tensor bytes (zip structure intact): refused in one line, last-prev used
    assert zero_tensor_bytes(last_path) > 0
    resumed = moedrive_in_process(*fit_args(run))  # the re-run command (the kill above was a real process)
    out = resumed.stdout + resumed.stderr
    damaged = [line for line in out.splitlines() if "is damaged" in line]
    assert len(damaged) == 1 and f"checkpoint {last_path} is damaged: its tensor bytes changed" in damaged[0]
    assert f"resuming from {checkpoints / 'last-prev.ckpt'} (step {FINAL_STEP})" in out
    assert results(run) == baseline["results"]  # not the epoch 2 of a re-measurement after the fit
    assert same_weights(checkpoints / "best.ckpt", baseline["dir"] / "checkpoints" / "best.ckpt")
    assert outcomes(run) == ["preempted", "finished"]


@pytest.mark.slow
def test_ctrl_c_during_fit_saves_a_checkpoint_exits_130_and_records_interrupted(tmp_path):
    run = tmp_path / "run"
    held_at = 3
    rc = interrupt(start_fit(run, hold_at=held_at), run, held_at, signal.SIGINT)
    log = (tmp_path / "run.log").read_text()
    assert rc == 130, log[-3000:]
    last = run / "checkpoints" / "last.ckpt"
    errors = [line for line in log.splitlines() if line.startswith("moedrive: error:")]
    assert errors == [
        f"moedrive: error: Ctrl-C (SIGINT) received: saved {last} at step {held_at + 1} (epoch 0); "
        f"re-run the same command to resume"
    ]
    assert "Traceback" not in log and "KeyboardInterrupt" not in log
    assert saved_step(last) == held_at + 1
    attempts = json.loads((run / "attempts.json").read_text())
    assert [a["outcome"] for a in attempts] == ["interrupted"] and attempts[0]["error"] == errors[0][17:]


# -- in process: a tiny model whose validation figure changes with its weights ------------------------------------
class Regressor(L.LightningModule):
    def __init__(self) -> None:
        super().__init__()
        self.layer = torch.nn.Linear(4, 1)
        self.validations: list[tuple[int, int, float]] = []

    def training_step(self, batch, batch_idx):
        x, y = batch
        return torch.nn.functional.mse_loss(self.layer(x), y)

    def validation_step(self, batch, batch_idx):
        x, y = batch
        self.log("val/l2_avg", torch.nn.functional.mse_loss(self.layer(x), y))

    def on_validation_epoch_end(self):
        if not self.trainer.sanity_checking:
            value = float(self.trainer.callback_metrics["val/l2_avg"])
            self.validations.append((self.current_epoch, self.global_step, value))

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.05)


def data(seed: int) -> DataLoader:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(32, 4, generator=g)
    return DataLoader(TensorDataset(x, x @ torch.tensor([[1.0], [-2.0], [0.5], [3.0]])), batch_size=4)


class Killed(BaseException):
    """Stands in for kill -9: nothing after it runs (Lightning's checkpoint callbacks save nothing on it)."""


class KillInValidation(L.Callback):
    def __init__(self, epoch: int) -> None:
        self.epoch = epoch

    def on_validation_batch_start(self, trainer, *args):
        if trainer.current_epoch == self.epoch and not trainer.sanity_checking:
            raise Killed


def tiny_trainer(folder, *callbacks) -> L.Trainer:
    checkpoints = [
        ModelCheckpoint(dirpath=folder, filename="best", monitor="val/l2_avg", save_last=True,
                        enable_version_counter=False),
        ModelCheckpoint(dirpath=folder, filename="last", every_n_train_steps=1, enable_version_counter=False),
    ]  # fmt: skip
    return L.Trainer(
        max_epochs=3, logger=False, enable_progress_bar=False, enable_model_summary=False,
        callbacks=[*callbacks, *crash_safety_callbacks(folder / "last.ckpt"), *checkpoints],
        plugins=[AtomicCheckpointIO()], num_sanity_val_steps=0, deterministic=True,
    )  # fmt: skip


def test_a_kill_in_a_middle_epochs_validation_resumes_into_it_then_trains_on(tmp_path):
    L.seed_everything(0, verbose=False)
    uninterrupted = Regressor()
    tiny_trainer(tmp_path / "a").fit(uninterrupted, data(0), data(1))
    epochs = [e for e, _, _ in uninterrupted.validations]
    assert epochs == [0, 1, 2]

    L.seed_everything(0, verbose=False)
    with pytest.raises(Killed):
        tiny_trainer(tmp_path / "b", KillInValidation(epoch=1)).fit(Regressor(), data(0), data(1))
    assert load(tmp_path / "b" / "last.ckpt")["callbacks"]["ValidationState"]["validation_pending"]
    resumed = Regressor()
    trainer = tiny_trainer(tmp_path / "b")
    trainer.fit(resumed, data(0), data(1), ckpt_path=tmp_path / "b" / "last.ckpt", weights_only=True)
    assert (
        resumed.validations == uninterrupted.validations[1:]
    )  # epoch 1's validation first, once, then epoch 2
    assert same_weights(tmp_path / "a" / "best.ckpt", tmp_path / "b" / "best.ckpt")
    assert same_weights(tmp_path / "a" / "last.ckpt", tmp_path / "b" / "last.ckpt")


# -- a full disk ------------------------------------------------------------------------------------------------
def full_disk_for(name: str, from_write: int = 1, room: int = 4096):
    """An ``open`` for moedrive.runs under which the ``from_write``-th and later writes of ``name`` fail with
    ENOSPC after ``room`` bytes: inside torch's zip writer, that surfaces as a RuntimeError."""
    real_open = open
    count = {"n": 0}

    class FullDisk(io.FileIO):
        written = 0

        def write(self, data):
            if self.written + len(data) > room:
                raise OSError(errno.ENOSPC, "No space left on device")
            self.written += len(data)
            return super().write(data)

    def fake_open(path, mode="r", *args, **kwargs):
        if mode == "wb" and str(path).split("/")[-1].startswith(f".{name}."):
            count["n"] += 1
            if count["n"] >= from_write:
                return FullDisk(path, "wb")
        return real_open(path, mode, *args, **kwargs)

    return fake_open


def error_lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith("moedrive: error:")]


def test_a_full_disk_during_training_keeps_the_previous_checkpoint_and_says_so_in_one_line(
    tmp_path, monkeypatch, capsys
):
    from moedrive.cli.main import main

    run = tmp_path / "run"
    monkeypatch.setattr(runs, "open", full_disk_for("last.ckpt", from_write=3), raising=False)
    assert main(fit_args(run)) == 1
    err = capsys.readouterr().err
    last = run / "checkpoints" / "last.ckpt"
    assert error_lines(err) == [
        f"moedrive: error: could not write checkpoint {last}: No space left on device; the previous last.ckpt is kept"
    ]
    assert "Traceback" not in err
    assert saved_step(last) == 2 and saved_step(run / "checkpoints" / "last-prev.ckpt") == 1
    assert not list(run.rglob("*.tmp"))
    attempts = json.loads((run / "attempts.json").read_text())
    assert (
        attempts[-1]["outcome"] == "failed: disk full" and attempts[-1]["error"] == error_lines(err)[0][17:]
    )


@pytest.mark.slow
def test_a_full_disk_when_metrics_json_is_written_keeps_the_previous_one(
    baseline, tmp_path, monkeypatch, capsys
):
    import shutil

    from moedrive.cli.main import main

    run = tmp_path / "run"
    shutil.copytree(baseline["dir"], run)
    before = (run / "metrics.json").read_bytes()
    monkeypatch.setattr(runs, "open", full_disk_for("metrics.json", room=100), raising=False)
    assert main(fit_args(run)) == 1  # resumes the finished run: nothing to train, its figures are rewritten
    err = capsys.readouterr().err
    metrics = run / "metrics.json"
    assert error_lines(err) == [
        f"moedrive: error: could not write {metrics}: No space left on device; the previous metrics.json is kept"
    ]
    assert metrics.read_bytes() == before and not list(run.rglob("*.tmp"))
    assert outcomes(run)[-1] == "failed: disk full"


# -- Ctrl-C in process: before training, and twice ---------------------------------------------------------------
class CtrlC(L.Callback):
    def __init__(self, at_step: int | None = None, times: int = 1) -> None:
        self.at_step, self.times = at_step, times

    def on_validation_batch_start(self, trainer, *args):
        if self.at_step is None and trainer.sanity_checking:
            os.kill(os.getpid(), signal.SIGINT)

    def on_train_batch_end(self, trainer, *args):
        if trainer.global_step == self.at_step:
            for _ in range(self.times):
                os.kill(os.getpid(), signal.SIGINT)


@pytest.fixture
def sigint_at_its_default():
    """SIGINT as a terminal's process has it: a background job (``cmd &``, nohup, some CI runners) starts
    with it ignored, and moedrive then rightly keeps it ignored -- this test is about the terminal case."""
    inherited = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, inherited)


def test_ctrl_c_before_training_or_twice_stops_at_once_with_130_and_says_what_is_left(
    tmp_path, sigint_at_its_default
):
    before = signal.getsignal(signal.SIGINT)
    trainer = tiny_trainer(tmp_path / "a", CtrlC(at_step=None))
    trainer.num_sanity_val_steps = 1
    with pytest.raises(Interrupted) as caught:
        trainer.fit(Regressor(), data(0), data(1))
    assert caught.value.exit_code == 130 and run_folder.outcome_of(caught.value) == "interrupted"
    assert str(caught.value) == (
        "Ctrl-C (SIGINT) received before training started: stopped without saving; no checkpoint was written"
    )
    assert not (tmp_path / "a").exists() or not list((tmp_path / "a").glob("*.ckpt"))
    with pytest.raises(KeyboardInterrupt):  # after the fit, Ctrl-C does what it did before it
        os.kill(os.getpid(), signal.SIGINT)

    with pytest.raises(Interrupted) as caught:
        tiny_trainer(tmp_path / "b", CtrlC(at_step=3, times=2)).fit(Regressor(), data(0), data(1))
    assert str(caught.value) == (
        f"Ctrl-C (SIGINT) received twice: stopped without saving; the last checkpoint is {tmp_path / 'b' / 'last.ckpt'}"
    )
    assert (
        saved_step(tmp_path / "b" / "last.ckpt") == 2
    )  # step 3's comes after this callback: nothing was saved

    with pytest.raises(Interrupted) as caught:  # once: saved at the end of the batch under way
        tiny_trainer(tmp_path / "c", CtrlC(at_step=3)).fit(Regressor(), data(0), data(1))
    assert str(caught.value).startswith(
        f"Ctrl-C (SIGINT) received: saved {tmp_path / 'c' / 'last.ckpt'} at step 3"
    )
    assert signal.getsignal(signal.SIGINT) == before

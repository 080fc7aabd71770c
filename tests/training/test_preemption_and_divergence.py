"""Signals and non-finite losses inside a real Lightning fit (a tiny model, in-process), and the CLI's exit."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import lightning as L
import pytest
import torch
from lightning.pytorch.callbacks import ModelCheckpoint
from torch.utils.data import DataLoader, TensorDataset

from moedrive.runs import RunError
from moedrive.testing import moedrive_in_process
from moedrive.training.crash_safety import (
    AtomicCheckpointIO,
    Diverged,
    Preempted,
    crash_safety_callbacks,
    inspect_checkpoint,
)


class Tiny(L.LightningModule):
    """Logs per-term losses as MoEDriveModule does; ``nan_at`` makes the ``traj`` term NaN at that step."""

    def __init__(self, nan_at: int | None = None, nan_val: bool = False) -> None:
        super().__init__()
        self.layer = torch.nn.Linear(4, 1)
        self.nan_at, self.nan_val = nan_at, nan_val

    def training_step(self, batch, batch_idx):
        x, y = batch
        traj = torch.nn.functional.mse_loss(self.layer(x), y)
        if self.global_step == self.nan_at:
            traj = traj * float("nan")
        speed = torch.tensor(0.5)
        self.log_dict(
            {"train/traj": traj.detach(), "train/speed": speed, "train/loss": traj.detach() + speed}
        )
        return traj + speed

    def validation_step(self, batch, batch_idx):
        value = float("nan") if self.nan_val else 1.0
        self.log("val/l2_avg", torch.tensor(value))

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.01)


def loader():
    g = torch.Generator().manual_seed(0)
    return DataLoader(
        TensorDataset(torch.randn(32, 4, generator=g), torch.randn(32, 1, generator=g)), batch_size=4
    )


def trainer(tmp_path, *callbacks, epochs: int = 1) -> L.Trainer:
    checkpoints = [
        ModelCheckpoint(
            dirpath=tmp_path,
            filename="best",
            monitor="val/l2_avg",
            save_last=True,
            enable_version_counter=False,
        ),
        ModelCheckpoint(
            dirpath=tmp_path, filename="last", every_n_train_steps=1, enable_version_counter=False
        ),
    ]
    return L.Trainer(
        max_epochs=epochs, logger=False, enable_progress_bar=False, enable_model_summary=False,
        callbacks=[*callbacks, *crash_safety_callbacks(tmp_path / "last.ckpt"), *checkpoints],
        plugins=[AtomicCheckpointIO()], limit_val_batches=1, num_sanity_val_steps=0,
    )  # fmt: skip


class SendSignal(L.Callback):
    def __init__(self, signum: int, at_step: int) -> None:
        self.signum, self.at_step = signum, at_step

    def on_train_batch_end(self, trainer, *args):
        if trainer.global_step == self.at_step:
            os.kill(os.getpid(), self.signum)


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGUSR1])
def test_signal_saves_last_at_the_current_step_and_exits_128_plus_signal(tmp_path, signum):
    before = signal.getsignal(signum)
    with pytest.raises(Preempted) as caught:
        trainer(tmp_path, SendSignal(signum, at_step=3)).fit(Tiny(), loader(), loader())
    assert caught.value.exit_code == 128 + signum and isinstance(caught.value, RunError)
    name = signal.Signals(signum).name
    assert str(caught.value).startswith(
        f"{name} received: saved {tmp_path / 'last.ckpt'} at step 3 (epoch 0)"
    )
    assert inspect_checkpoint(tmp_path / "last.ckpt", for_resume=True).global_step == 3
    assert signal.getsignal(signum) == before  # the process's own handler is back


class FakeSubmititHandler:
    """Stands in for submitit's SignalHandler: requeues the job and exits."""

    calls: list[tuple[int, bool]] = []

    def checkpoint_and_try_requeue(self, signum, frame):
        FakeSubmititHandler.calls.append((signum, self.last.exists()))
        raise SystemExit(-1)


FakeSubmititHandler.__module__ = "submitit.core.job_environment"


def test_under_submitit_the_checkpoint_comes_first_then_submitit_requeues(tmp_path):
    fake = FakeSubmititHandler()
    fake.last = tmp_path / "last.ckpt"
    previous = signal.signal(signal.SIGUSR2, fake.checkpoint_and_try_requeue)
    try:
        with pytest.raises(SystemExit):
            trainer(tmp_path, SendSignal(signal.SIGUSR2, at_step=2)).fit(Tiny(), loader(), loader())
    finally:
        signal.signal(signal.SIGUSR2, previous)
    assert FakeSubmititHandler.calls == [(signal.SIGUSR2, True)]
    assert inspect_checkpoint(tmp_path / "last.ckpt").global_step == 2


def test_non_finite_loss_stops_before_backward_naming_step_and_term(tmp_path):
    with pytest.raises(Diverged) as caught:
        trainer(tmp_path).fit(Tiny(nan_at=5), loader(), loader())
    message = str(caught.value)
    assert message.startswith("training diverged: non-finite loss at step 5 (epoch 0, batch 5): ")
    assert (
        "train/loss=nan, train/traj=nan" in message and "train/speed" not in message and "\n" not in message
    )
    last = inspect_checkpoint(tmp_path / "last.ckpt", for_resume=True)  # finite weights, the step before
    assert last.global_step == 5 and not (tmp_path / "best.ckpt").exists()


def test_non_finite_validation_figure_never_becomes_best_or_last(tmp_path):
    with pytest.raises(Diverged, match=r"non-finite validation figure at step 8 .*val/l2_avg=nan"):
        trainer(tmp_path).fit(Tiny(nan_val=True), loader(), loader())
    assert not (tmp_path / "best.ckpt").exists()
    assert inspect_checkpoint(tmp_path / "last.ckpt").global_step == 8  # the step-wise one, before validation


def test_diverging_learning_rate_exits_1_naming_the_loss_and_leaves_strict_json(tmp_path):
    result = moedrive_in_process(
        "fit", "experiment=geminus", "data=synthetic", "data.dataset.num_samples={train:64,val:16,test:16}",
        "data.batch_size=16", "trainer.max_epochs=2", "optimizer.lr=1e6", "trainer.enable_progress_bar=false",
        f"hydra.run.dir={tmp_path}", check=False,
    )  # fmt: skip
    assert result.returncode == 1, result.stderr
    errors = [line for line in result.stderr.splitlines() if line.startswith("moedrive: error:")]
    assert len(errors) == 1 and "training diverged: non-finite loss at step " in errors[0]
    assert "train/loss=nan" in errors[0] or "train/loss=inf" in errors[0]
    assert "Traceback" not in result.stderr
    for path in (tmp_path / "checkpoints").glob("*.ckpt"):
        inspect_checkpoint(path)  # raises on NaN weights

    def refuse(constant):
        raise ValueError(f"not strict JSON: {constant}")

    for path in tmp_path.glob("*.json"):
        json.loads(path.read_text(), parse_constant=refuse)
    assert not (tmp_path / "metrics.json").exists()
    assert json.loads((tmp_path / "attempts.json").read_text())[-1]["outcome"] == "diverged"


class SignalDispositions(torch.utils.data.Dataset):
    def __len__(self):
        return 2

    def __getitem__(self, i):
        return torch.tensor([signal.getsignal(s) == signal.SIG_IGN for s in (signal.SIGTERM, signal.SIGUSR1)])


def test_loader_workers_leave_preemption_signals_to_the_main_process(monkeypatch):
    from moedrive.training.datamodule import DrivingDataModule

    datamodule = DrivingDataModule(
        {"name": "synthetic"}, batch_size=2, eval_batch_size=2, num_workers=1, seed=0
    )
    monkeypatch.setattr(datamodule, "dataset", lambda split: SignalDispositions())
    for loader in (datamodule.train_dataloader(), datamodule.val_dataloader()):
        (batch,) = list(loader)
        assert batch.all()  # both signals ignored in the worker
    assert signal.getsignal(signal.SIGTERM) != signal.SIG_IGN  # not in this process


class SignalDuringSanityCheck(L.Callback):
    def on_sanity_check_start(self, trainer, pl_module):
        os.kill(os.getpid(), signal.SIGTERM)  # Lightning's own handler is the one installed now


def test_sigterm_before_training_starts_stops_after_the_first_step_not_with_exit_0(tmp_path):
    run = trainer(tmp_path, SignalDuringSanityCheck())
    run.num_sanity_val_steps = 1
    with pytest.raises(Preempted) as caught:
        run.fit(Tiny(), loader(), loader())
    assert caught.value.exit_code == 143
    assert inspect_checkpoint(tmp_path / "last.ckpt", for_resume=True).global_step == 1


_HELD_AT_EXIT = """
import sys
import torch
from moedrive.training.datamodule import DrivingDataModule

class Numbers(torch.utils.data.Dataset):
    def __len__(self):
        return 8

    def __getitem__(self, i):
        return torch.tensor(i)

dm = DrivingDataModule({"name": "synthetic"}, batch_size=2, eval_batch_size=2, num_workers=1, seed=0)
dm.dataset = lambda split: Numbers()
train = dm.train_dataloader()
list(train)  # persistent workers: the finished epoch's iterator stays on the loader
held = iter(dm.val_dataloader())
next(held)  # an iterator in mid-epoch, still referenced at exit
print("exiting", flush=True)
"""


def test_workers_of_loaders_still_held_at_exit_do_not_hang_the_interpreter():
    """Workers ignore SIGTERM; multiprocessing's exit handler terminates and joins daemonic children, so a loader
    iterator still referenced at exit used to leave the process waiting forever. moedrive's loaders shut their
    workers down first."""
    result = subprocess.run(
        [sys.executable, "-c", _HELD_AT_EXIT], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip() == "exiting"


def test_a_queue_whose_finaliser_ran_is_known_to_send_nothing_more():
    """What tells moedrive's shutdown that a worker's stop message cannot arrive (so that it kills the worker at
    once, where torch waits 5 s per worker): the queue's feeder thread has been told to stop."""
    import multiprocessing

    from moedrive.training.crash_safety.data_order import _cannot_send

    queue = multiprocessing.get_context("fork").Queue()
    assert not _cannot_send(queue)  # no feeder thread yet: a put starts one
    queue.put(1)
    assert queue.get(timeout=10) == 1 and not _cannot_send(queue)
    queue._close()  # what the garbage collector's finaliser does (close() without marking the queue closed)
    assert _cannot_send(queue)
    queue.cancel_join_thread()


def test_workers_of_an_iterator_freed_in_a_reference_cycle_are_ended(monkeypatch):
    """The garbage collector runs the index queues' finalisers before the iterator's own, so the stop message
    never reaches the workers; they ignore SIGTERM, so torch's fallback cannot end them: moedrive's loaders do."""
    import gc

    from moedrive.training.datamodule import DrivingDataModule

    datamodule = DrivingDataModule(
        {"name": "synthetic"}, batch_size=2, eval_batch_size=2, num_workers=1, seed=0
    )
    monkeypatch.setattr(datamodule, "dataset", lambda split: SignalDispositions())
    loader = datamodule.val_dataloader()
    iterator = iter(loader)
    next(iterator)
    workers = list(iterator._workers)
    assert all(worker.is_alive() for worker in workers)
    iterator.cycle = iterator  # freed only by the collector
    del iterator, loader
    gc.collect()
    for worker in workers:
        worker.join(timeout=15.0)
    assert not any(worker.is_alive() for worker in workers)

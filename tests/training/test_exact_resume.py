"""kill -9 / SIGTERM / a damaged last.ckpt, then the same command again: the figures of an uninterrupted run."""

from __future__ import annotations

import json
import signal

import pytest
import torch
from fit_runs import STEPS_PER_EPOCH, fit_args, interrupt, results, saved_step, start_fit

from moedrive.testing import moedrive_in_process
from moedrive.training.crash_safety import ResumableDataLoader, ResumableSampler


def test_checkpoint_carries_loader_position_and_every_rng(baseline):
    checkpoint = torch.load(
        baseline["dir"] / "checkpoints" / "last.ckpt", weights_only=True, map_location="cpu"
    )
    (loader,) = checkpoint["loops"]["fit_loop"]["state_dict"]["combined_loader"]
    assert loader == {
        "epoch": 1, "batches": STEPS_PER_EPOCH, "epoch_done": True, "seed": 0, "num_samples": 128,
        "batch_size": 16, "num_replicas": 1,
    }  # fmt: skip
    rng = checkpoint["callbacks"]["RandomStateCheckpoint"]
    assert set(rng) >= {"python", "numpy", "numpy_gauss", "torch"}
    assert (
        rng["torch"].dtype == torch.uint8 and len(rng["python"][1]) == 625 and rng["numpy"][1].numel() == 624
    )


def test_loader_resumes_at_the_saved_batch_and_the_order_depends_on_seed_and_epoch_only():
    dataset = list(range(50))

    def loader(seed=3):
        return ResumableDataLoader(dataset, batch_size=4, sampler=ResumableSampler(dataset, seed=seed))

    full = loader()
    full.sampler.set_epoch(2)
    epoch2 = [b.tolist() for b in full]
    again = loader()
    again.sampler.set_epoch(2)
    assert [b.tolist() for b in again] == epoch2  # a new process, same (seed, epoch): same order
    other = loader()
    other.sampler.set_epoch(1)
    assert [b.tolist() for b in other] != epoch2
    resumed = loader()
    resumed.load_state_dict({"epoch": 2, "batches": 5, "epoch_done": False, "seed": 3, "num_samples": 50,
                             "batch_size": 4, "num_replicas": 1})  # fmt: skip
    assert [b.tolist() for b in resumed] == epoch2[5:] and len(resumed) == 13
    assert sorted(sum(epoch2, [])) == dataset
    after_epoch = loader()
    after_epoch.load_state_dict({"epoch": 2, "batches": 13, "epoch_done": True, "seed": 3, "num_samples": 50,
                                 "batch_size": 4, "num_replicas": 1})  # fmt: skip
    assert after_epoch.sampler.epoch == 3 and len([b for b in after_epoch]) == 13


@pytest.mark.slow
def test_kill9_mid_epoch_then_damaged_last_then_sigterm_resumes_to_the_uninterrupted_figures(
    baseline, tmp_path
):
    run = tmp_path / "run"
    checkpoints = run / "checkpoints"
    killed_at = 3  # mid-epoch 0
    rc = interrupt(start_fit(run, hold_at=killed_at), run, killed_at, signal.SIGKILL)
    assert rc == -signal.SIGKILL
    assert saved_step(checkpoints / "last.ckpt") == killed_at and not (run / "metrics.json").exists()

    # damage last.ckpt as a crash on a filesystem without atomic renames could; the step before is intact
    previous = saved_step(checkpoints / "last-prev.ckpt")
    assert previous == killed_at - 1
    last = checkpoints / "last.ckpt"
    last.write_bytes(last.read_bytes()[: last.stat().st_size // 2])

    held_at = STEPS_PER_EPOCH + 3  # mid-epoch 1
    rc = interrupt(start_fit(run, hold_at=held_at), run, held_at, signal.SIGTERM)
    log = (tmp_path / "run.log").read_text()
    damaged = [line for line in log.splitlines() if "last.ckpt is damaged" in line]
    assert len(damaged) == 1 and str(last) in damaged[0]
    assert f"resuming from {checkpoints / 'last-prev.ckpt'} (step {previous})" in log
    assert rc == 143  # 128 + SIGTERM: a scheduler sees a preempted job, not a success
    stopped_at = saved_step(last)
    assert stopped_at == held_at + 1  # the batch under way when the signal came is finished, then saved
    assert f"moedrive: error: SIGTERM received: saved {last} at step {stopped_at}" in log
    assert not (run / "metrics.json").exists()

    resumed = moedrive_in_process(*fit_args(run))  # the re-run command (the kill above was a real process)
    assert f"resuming from {last} (step {stopped_at})" in resumed.stdout + resumed.stderr
    assert results(run) == baseline["results"]  # exactly equal, float32 on CPU
    attempts = json.loads((run / "attempts.json").read_text())
    assert [a["outcome"] for a in attempts] == ["killed", "preempted", "finished"]
    assert attempts[2]["resumed_step"] == stopped_at
    assert (run / "logs" / "metrics.csv").is_file() and (run / "logs" / "attempt-2" / "metrics.csv").is_file()


@pytest.mark.slow
def test_kill9_at_an_epoch_boundary_resumes_to_the_uninterrupted_figures(baseline, tmp_path):
    run = tmp_path / "run"
    rc = interrupt(start_fit(run, hold_at=STEPS_PER_EPOCH), run, STEPS_PER_EPOCH, signal.SIGKILL)
    assert rc == -signal.SIGKILL and (run / "checkpoints" / "best.ckpt").is_file()
    assert saved_step(run / "checkpoints" / "last.ckpt") == STEPS_PER_EPOCH  # after epoch 0's validation
    moedrive_in_process(*fit_args(run))
    assert results(run) == baseline["results"]

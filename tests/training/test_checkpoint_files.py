"""Checkpoint and JSON files: atomic writes, a failed write (ENOSPC), truncated checkpoints and the fallback."""

from __future__ import annotations

import errno
import json
import logging

import pytest
import torch

import moedrive.runs as runs
import moedrive.training.reliability as reliability
from moedrive.runs import atomic_write_text, dumps_strict, write_json
from moedrive.training.reliability import (
    AtomicCheckpointIO,
    CheckpointWriteError,
    DamagedCheckpoint,
    Diverged,
    inspect_checkpoint,
    resume_checkpoint,
)


def checkpoint(step: int, value: float = 1.0) -> dict:
    return {
        "state_dict": {"w": torch.full((64, 64), value), "n": torch.tensor(step)},
        "loops": {}, "optimizer_states": [], "global_step": step, "epoch": step // 10,
    }  # fmt: skip


def raise_midway(payload_bytes: int = 1000):
    """A torch.save that writes part of the file, then fails as a full disk does."""

    def save(obj, handle, *args, **kwargs):
        handle.write(b"x" * payload_bytes)
        raise OSError(errno.ENOSPC, "No space left on device")

    return save


def test_failed_write_leaves_the_previous_checkpoint_and_no_temp_file(tmp_path, monkeypatch):
    io = AtomicCheckpointIO()
    last = tmp_path / "last.ckpt"
    io.save_checkpoint(checkpoint(5), last)
    before = last.read_bytes()
    monkeypatch.setattr(reliability.torch, "save", raise_midway())
    with pytest.raises(CheckpointWriteError) as caught:
        io.save_checkpoint(checkpoint(6), last)
    assert (
        str(caught.value)
        == f"could not write checkpoint {last}: No space left on device; the previous last.ckpt is kept"
    )
    assert last.read_bytes() == before and inspect_checkpoint(last, for_resume=True).global_step == 5
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.ckpt"]  # no temp file, no rotation


def test_last_is_rotated_to_last_prev_and_non_finite_weights_are_never_written(tmp_path):
    io = AtomicCheckpointIO()
    last = tmp_path / "last.ckpt"
    for step in (1, 2, 3):
        io.save_checkpoint(checkpoint(step), last)
    assert inspect_checkpoint(last).global_step == 3
    assert inspect_checkpoint(tmp_path / "last-prev.ckpt").global_step == 2
    with pytest.raises(Diverged, match=r"refusing to write .*last.ckpt: non-finite weights at step 4 \(w\)"):
        io.save_checkpoint(checkpoint(4, value=float("nan")), last)
    assert (
        inspect_checkpoint(last).global_step == 3
        and inspect_checkpoint(tmp_path / "last-prev.ckpt").global_step == 2
    )


def test_truncated_last_is_named_and_resume_falls_back_to_the_newest_intact(tmp_path, caplog):
    io = AtomicCheckpointIO()
    io.save_checkpoint(checkpoint(10), tmp_path / "best.ckpt")
    for step in (11, 12):
        io.save_checkpoint(checkpoint(step), tmp_path / "last.ckpt")
    assert resume_checkpoint(tmp_path).global_step == 12
    last = tmp_path / "last.ckpt"
    last.write_bytes(last.read_bytes()[:4096])
    (tmp_path / ".last.ckpt.abc123.tmp").write_bytes(b"half a write")  # left by a kill during a save
    with caplog.at_level(logging.WARNING, logger="moedrive"):
        chosen = resume_checkpoint(tmp_path)
    assert chosen.path == tmp_path / "last-prev.ckpt" and chosen.global_step == 11
    damaged = [r.getMessage() for r in caplog.records if "damaged" in r.getMessage()]
    assert len(damaged) == 1 and damaged[0].startswith(f"checkpoint {last} is damaged (4096 bytes, ")
    assert "\n" not in damaged[0] and not (tmp_path / ".last.ckpt.abc123.tmp").exists()

    (tmp_path / "last-prev.ckpt").write_bytes(b"")
    assert resume_checkpoint(tmp_path).path == tmp_path / "best.ckpt"  # the last resort: best, step 10
    (tmp_path / "best.ckpt").write_bytes(b"not a checkpoint")
    with pytest.raises(DamagedCheckpoint) as caught:
        resume_checkpoint(tmp_path)
    message = str(caught.value)
    assert "\n" not in message and message.startswith(f"no intact checkpoint to resume from in {tmp_path}: ")
    assert all(name in message for name in ("last.ckpt", "last-prev.ckpt", "best.ckpt", "resume=false"))
    assert resume_checkpoint(tmp_path / "nothing-here") is None


def test_a_checkpoint_without_training_state_cannot_resume(tmp_path):
    path = tmp_path / "weights.ckpt"
    torch.save({"state_dict": {"w": torch.ones(2)}}, path)
    assert inspect_checkpoint(path).global_step == -1  # fine to evaluate
    with pytest.raises(DamagedCheckpoint, match="cannot resume training: it has no loops, optimizer_states"):
        inspect_checkpoint(path, for_resume=True)


def strict_loads(text: str):
    def refuse(constant):
        raise ValueError(f"non-standard JSON constant {constant}")

    return json.loads(text, parse_constant=refuse)


def test_metrics_json_is_strict_json_with_null_for_non_finite_figures(tmp_path):
    metrics = {"l2": {"0.5": float("nan"), "1.0": 1.5}, "l2_avg": float("inf"), "t": torch.tensor(float("-inf")),
               "n": torch.tensor(3), "ok": [0.25, float("nan")]}  # fmt: skip
    path = write_json(tmp_path / "metrics.json", metrics)
    assert strict_loads(path.read_text()) == {"l2": {"0.5": None, "1.0": 1.5}, "l2_avg": None, "t": None,
                                              "n": 3, "ok": [0.25, None]}  # fmt: skip
    with pytest.raises(ValueError):
        strict_loads(json.dumps({"x": float("nan")}))  # what json.dumps writes by default is not strict JSON
    assert strict_loads(dumps_strict(float("nan"))) is None


def test_failed_json_write_keeps_the_previous_file(tmp_path, monkeypatch):
    path = atomic_write_text(tmp_path / "metrics.json", '{"l2_avg": 1.0}\n')

    def full_disk(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(runs.os, "fsync", full_disk)
    with pytest.raises(OSError, match="No space left"):
        write_json(path, {"l2_avg": 2.0})
    assert path.read_text() == '{"l2_avg": 1.0}\n' and [p.name for p in tmp_path.iterdir()] == [
        "metrics.json"
    ]

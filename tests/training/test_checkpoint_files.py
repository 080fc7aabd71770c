"""Checkpoint and JSON files: atomic writes, a failed write (ENOSPC), truncated checkpoints and the fallback."""

from __future__ import annotations

import errno
import io
import json
import logging

import pytest
import torch

import moedrive.run_folder as run_folder
import moedrive.runs as runs
import moedrive.training.crash_safety.checkpoint_files as checkpoint_files
from moedrive.runs import atomic_write_text, dumps_strict, write_json
from moedrive.training.crash_safety import (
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
    monkeypatch.setattr(checkpoint_files.torch, "save", raise_midway())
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


def full_disk_after(limit: int):
    """An ``open`` for moedrive.runs whose files raise ENOSPC once ``limit`` bytes are written: a full disk."""

    class FullDisk(io.FileIO):
        written = 0

        def write(self, data):
            if FullDisk.written + len(data) > limit:
                raise OSError(errno.ENOSPC, "No space left on device")
            FullDisk.written += len(data)
            return super().write(data)

    def fake_open(path, mode="r", *args, **kwargs):
        assert mode == "wb", mode
        return FullDisk(path, "wb")

    return fake_open


def test_full_disk_inside_torchs_zip_writer_keeps_the_previous_checkpoint_in_one_line(tmp_path, monkeypatch):
    """torch's zip writer turns the file's OSError into a RuntimeError: still a one-line write error."""
    io_ = AtomicCheckpointIO()
    last = tmp_path / "last.ckpt"
    io_.save_checkpoint(checkpoint(5), last)
    io_.save_checkpoint(checkpoint(6), last)
    before, prev_before = last.read_bytes(), (tmp_path / "last-prev.ckpt").read_bytes()
    monkeypatch.setattr(runs, "open", full_disk_after(4096), raising=False)
    with pytest.raises(RuntimeError) as raw:  # what torch itself raises (the reason of the issue)
        torch.save(checkpoint(7), runs.open(tmp_path / "probe", "wb"))
    assert not isinstance(raw.value, OSError)
    (tmp_path / "probe").unlink()
    with pytest.raises(CheckpointWriteError) as caught:
        io_.save_checkpoint(checkpoint(7), last)
    error = caught.value
    assert (
        str(error)
        == f"could not write checkpoint {last}: No space left on device; the previous last.ckpt is kept"
    )
    assert error.disk_full and error.errno == errno.ENOSPC and error.path == last
    assert run_folder.outcome_of(error) == "failed: disk full"
    assert last.read_bytes() == before and (tmp_path / "last-prev.ckpt").read_bytes() == prev_before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last-prev.ckpt", "last.ckpt"]  # no temp file


def test_atomic_open_keeps_the_previous_file_on_any_failure_and_reraises_bugs_unchanged(tmp_path):
    path = atomic_write_text(tmp_path / "report.md", "old\n")
    with pytest.raises(ZeroDivisionError), runs.atomic_open(path) as handle:  # a bug: not a write error
        handle.write(b"new, half")
        1 / 0  # noqa: B018
    with pytest.raises(KeyboardInterrupt), runs.atomic_open(path) as handle:
        handle.write(b"new, half")
        raise KeyboardInterrupt
    with pytest.raises(runs.FileWriteError) as caught, runs.atomic_open(path, "report") as handle:
        handle.write(b"new, half")
        raise OSError(errno.EIO, "Input/output error")
    assert (
        str(caught.value)
        == f"could not write report {path}: Input/output error; the previous report.md is kept"
    )
    assert not caught.value.disk_full and run_folder.outcome_of(caught.value) == "failed"
    assert path.read_text() == "old\n" and [p.name for p in tmp_path.iterdir()] == ["report.md"]
    with runs.atomic_open(path) as handle:
        handle.write(b"new\n")
    assert path.read_text() == "new\n" and [p.name for p in tmp_path.iterdir()] == ["report.md"]


def test_temp_files_of_killed_writes_are_removed_when_the_next_run_takes_the_folder(tmp_path):
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    left = [run / ".metrics.json.k2j4x9_a.tmp", run / ".attempts.json.abcdefgh.tmp", run / ".config.yaml.q1w2e3r4.tmp",
            run / "checkpoints" / ".last-prev.ckpt.zz9_yy8x.tmp"]  # fmt: skip
    for path in left:
        path.write_bytes(b"half a write")
    kept = [run / "notes.tmp", run / ".hidden", run / "checkpoints" / "last.ckpt"]
    for path in kept:
        path.write_bytes(b"user file")
    with run_folder.run_guard(run, "fit"):
        assert not any(p.exists() for p in left) and all(p.exists() for p in kept)
    assert sorted(p.name for p in run.iterdir() if p.name.endswith(".tmp")) == ["notes.tmp"]


def test_zeroed_tensor_bytes_are_refused_and_resume_falls_back_to_last_prev_in_one_line(tmp_path, caplog):
    from fit_runs import zero_tensor_bytes

    from moedrive.inference import CheckpointError, read_checkpoint

    io_ = AtomicCheckpointIO()
    last, prev = tmp_path / "last.ckpt", tmp_path / "last-prev.ckpt"
    for step in (11, 12):
        io_.save_checkpoint(checkpoint(step, value=0.5), last)
    assert zero_tensor_bytes(last) >= 64 * 64 * 4
    zeroed = torch.load(last, weights_only=True)  # what torch itself makes of it: a valid, wrong checkpoint
    assert zeroed["global_step"] == 12 and float(zeroed["state_dict"]["w"].abs().sum()) == 0.0
    with pytest.raises(DamagedCheckpoint) as caught:
        inspect_checkpoint(last)
    assert str(caught.value).startswith(
        f"checkpoint {last} is damaged: its tensor bytes changed since it was written"
    )
    with pytest.raises(CheckpointError, match="the checkpoint is damaged: its tensor bytes changed"):
        read_checkpoint(last)  # inference, export, ckpt_path=... of test/validate/tau-sweep
    with caplog.at_level(logging.WARNING, logger="moedrive"):
        chosen = resume_checkpoint(tmp_path)
    assert chosen.path == prev and chosen.global_step == 11
    lines = [r.getMessage() for r in caplog.records]
    assert [line for line in lines if "damaged" in line] == [str(caught.value)]
    assert lines[-1] == f"resuming from {prev} (step 11) instead"
    # the resumed run's next save must not rotate the damaged file into last-prev.ckpt
    io_.save_checkpoint(checkpoint(12, value=0.5), last)
    assert inspect_checkpoint(prev).global_step == 11 and inspect_checkpoint(last).global_step == 12


def test_missing_last_resumes_from_last_prev_and_a_folder_with_only_other_checkpoints_is_refused(
    tmp_path, caplog
):
    from omegaconf import OmegaConf

    from moedrive.cli.run_config import resume_decision

    run = tmp_path / "run"
    folder = run / "checkpoints"
    io_ = AtomicCheckpointIO()
    io_.save_checkpoint(checkpoint(4), folder / "best.ckpt")
    for step in (6, 7):
        io_.save_checkpoint(checkpoint(step), folder / "last.ckpt")
    (folder / "last.ckpt").unlink()
    cfg = {"seed": 0, "model": {"name": "x"}}
    (run / "config.yaml").write_text(OmegaConf.to_yaml(cfg))
    first = resume_decision(run, cfg, resume=True)
    assert (
        first == folder / "last.ckpt"
    )  # not None: a fresh start would overwrite last-prev.ckpt and best.ckpt
    with caplog.at_level(logging.WARNING, logger="moedrive"):
        chosen = resume_checkpoint(folder, first)
    assert chosen.path == folder / "last-prev.ckpt" and chosen.global_step == 6
    assert [r.getMessage() for r in caplog.records] == [
        f"checkpoint {folder / 'last.ckpt'} is missing",
        f"resuming from {folder / 'last-prev.ckpt'} (step 6) instead",
    ]
    assert resume_decision(run, cfg, resume=False) is None
    for name in ("last-prev.ckpt", "best.ckpt"):
        (folder / name).rename(folder / f"epoch-{name}")
    assert resume_decision(run, cfg, resume=True) is not None
    with pytest.raises(DamagedCheckpoint) as caught:
        resume_checkpoint(folder, first)
    assert str(caught.value) == (
        f"{folder} holds checkpoints (epoch-best.ckpt, epoch-last-prev.ckpt) but no last.ckpt, last-prev.ckpt or "
        f"best.ckpt to resume from; resume one with ckpt_path=..., or start over with resume=false"
    )
    assert resume_decision(tmp_path / "fresh", cfg, resume=True) is None  # nothing there: a fresh start

"""Run folders: one process at a time (a lock naming its holder), earlier attempts kept, evaluations apart."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import pytest

from moedrive.run_folder import (
    RunFolderLock,
    RunFolderLocked,
    archive_logs,
    begin_attempt,
    end_attempt,
    metrics_path,
    read_attempts,
)
from moedrive.testing import moedrive_in_process, run_moedrive

HOLD = "import sys, time; from moedrive.run_folder import RunFolderLock; RunFolderLock(sys.argv[1]).acquire(); " \
       "print('held', flush=True); time.sleep(600)"  # fmt: skip


def hold_lock(run_dir) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(run_dir)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_second_process_is_refused_naming_the_pid_and_a_dead_holder_is_taken_over(tmp_path):
    holder = hold_lock(tmp_path)
    try:
        with pytest.raises(RunFolderLocked) as caught:
            RunFolderLock(tmp_path).acquire()
        assert f"run folder {tmp_path} is in use by PID {holder.pid} on " in str(caught.value)
    finally:
        holder.kill()  # kill -9: the lock file still names it, but the kernel dropped its flock
        holder.wait()
    assert json.loads((tmp_path / ".lock").read_text())["pid"] == holder.pid
    with RunFolderLock(tmp_path) as lock:
        assert lock.took_over_stale and lock.previous["pid"] == holder.pid
        assert json.loads((tmp_path / ".lock").read_text())["pid"] == os.getpid()
    assert (tmp_path / ".lock").read_text() == ""  # released: nobody holds it, nothing stale to report
    with RunFolderLock(tmp_path) as lock:
        assert not lock.took_over_stale


def test_fit_on_a_folder_in_use_exits_1_with_one_line(tmp_path):
    holder = hold_lock(tmp_path)
    try:
        result = run_moedrive("fit", "experiment=single_expert", "data=synthetic", f"hydra.run.dir={tmp_path}",
                              check=False, timeout=300)  # fmt: skip
        refused_while_held = holder.poll() is None  # refused at once: it did not wait for the holder to end
    finally:
        holder.kill()
        holder.wait()
    assert refused_while_held and result.returncode == 1
    errors = [line for line in result.stderr.splitlines() if line.startswith("moedrive: error:")]
    assert errors == [
        f"moedrive: error: run folder {tmp_path} is in use by PID {holder.pid} on {os.uname().nodename} since "
        + json.loads((tmp_path / ".lock").read_text())["since"]
        + f" (lock {tmp_path / '.lock'}); wait for it to finish, stop it, or pick another folder (hydra.run.dir=...)"
    ]
    assert not (tmp_path / "checkpoints").exists() and not (tmp_path / "attempts.json").exists()


def test_attempts_are_recorded_and_earlier_logs_archived(tmp_path):
    logs = tmp_path / "logs"
    logs.mkdir()
    (logs / "metrics.csv").write_text("step,train/loss\n0,1.0\n")
    first = begin_attempt(tmp_path, "fit")
    archived = archive_logs(tmp_path)
    assert archived == logs / "attempt-1" and (archived / "metrics.csv").read_text().endswith("0,1.0\n")
    assert archive_logs(tmp_path) is None  # nothing new to keep
    (logs / "metrics.csv").write_text("step,train/loss\n5,0.5\n")
    assert archive_logs(tmp_path) == logs / "attempt-2"
    second = begin_attempt(tmp_path, "fit")  # the first never said how it ended: kill -9
    end_attempt(tmp_path, second, "preempted", error="SIGTERM received")
    attempts = read_attempts(tmp_path)
    assert [(a["attempt"], a["outcome"]) for a in attempts] == [(first, "killed"), (second, "preempted")]
    assert attempts[1]["pid"] == os.getpid() and attempts[1]["error"] == "SIGTERM received"


def test_an_attempt_handed_over_to_submitit_is_recorded_as_preempted(tmp_path):
    from moedrive.run_folder import mark_handed_over, run_guard

    with pytest.raises(SystemExit), run_guard(tmp_path, "fit"):
        mark_handed_over()
        raise SystemExit(-1)  # what submitit's requeue does
    with pytest.raises(RuntimeError), run_guard(tmp_path, "fit"):
        raise RuntimeError("boom")
    assert [(a["outcome"], a.get("error")) for a in read_attempts(tmp_path)] == [
        ("preempted", "-1"),
        ("failed", "boom"),
    ]
    assert (tmp_path / ".lock").read_text() == ""  # released after each


def test_evaluations_never_overwrite_a_fits_metrics(tmp_path):
    assert metrics_path(tmp_path, "test") == tmp_path / "metrics.json"  # its own folder
    (tmp_path / "metrics.json").write_text(json.dumps({"command": "fit", "l2_avg": 1.0}))
    assert metrics_path(tmp_path, "fit") == tmp_path / "metrics.json"
    assert metrics_path(tmp_path, "test") == tmp_path / "metrics-test.json"
    assert metrics_path(tmp_path, "validate") == tmp_path / "metrics-validate.json"
    other = tmp_path / "other"
    (other / "checkpoints").mkdir(parents=True)
    assert (
        metrics_path(other, "validate") == other / "metrics-validate.json"
    )  # a fit's folder, no metrics yet


def test_test_in_the_fits_folder_records_the_checkpoint_and_keeps_metrics_json(baseline, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(baseline["dir"], run)  # the shared baseline is only read
    fit_metrics = (run / "metrics.json").read_bytes()
    fit_config = (run / "config.yaml").read_bytes()
    last = run / "checkpoints" / "last.ckpt"
    moedrive_in_process(
        "test", f"ckpt_path={last}", f"hydra.run.dir={run}", "trainer.enable_progress_bar=false"
    )
    assert (run / "metrics.json").read_bytes() == fit_metrics
    assert (run / "config.yaml").read_bytes() == fit_config  # the fit's resume rule still reads its own
    assert (run / "config-test.yaml").is_file()
    tested = json.loads((run / "metrics-test.json").read_text())
    assert tested["command"] == "test" and tested["stage"] == "test"
    assert tested["ckpt_path"] == str(last) and tested["ckpt_global_step"] == 16 and tested["ckpt_epoch"] == 1
    assert (run / "tables-test.md").is_file()

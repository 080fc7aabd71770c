"""Preemption as a cluster does it: a signal from SLURM, a requeue, a resumed job with the uninterrupted result.

Both jobs are held at a known step (moedrive.testing.HoldAtStep) until the signal arrives, so the preemption
checkpoint holds exactly that step however loaded the machine is.
"""

from __future__ import annotations

import json
import subprocess
import time

import pytest

from moedrive.pipeline import runner
from moedrive.testing import QUIET, read_metrics, run_moedrive

ARGS = [
    "experiment=single_expert", "data=synthetic", "data.dataset.num_samples={train:96,val:32,test:32}",
    "data.batch_size=16", "trainer.max_epochs=2", "trainer.deterministic=true", *QUIET,
]  # fmt: skip
ON_CLUSTER = [
    "+launcher=slurm", "hydra.launcher.partition=debug", "hydra.launcher.gpus_per_node=0",
    "hydra.launcher.cpus_per_task=1", "hydra.launcher.mem_gb=2",
]  # fmt: skip
FIGURES = ("l2", "l2_avg", "global_step", "expert_utilization")
HOLD_STEP = 3


def _hold(marker) -> list[str]:
    return ["+callbacks.hold._target_=moedrive.testing.HoldAtStep", f"+callbacks.hold.step={HOLD_STEP}",
            f"+callbacks.hold.marker={marker}", "+callbacks.hold.timeout_s=240"]  # fmt: skip


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory, flat):
    run_dir = tmp_path_factory.mktemp("uninterrupted")
    run_moedrive("fit", *ARGS, f"hydra.run.dir={run_dir}")
    metrics = read_metrics(run_dir)
    assert metrics["global_step"] == 2 * 96 // 16
    return flat({k: metrics[k] for k in FIGURES})


def _start(sweep, marker, *extra: str) -> subprocess.Popen:
    args = ["fit", "-m", *ARGS, *ON_CLUSTER, *_hold(marker), f"hydra.sweep.dir={sweep}", *extra]
    return runner.start(*args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _wait_for(marker, proc: subprocess.Popen, timeout_s: float = 240) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None and not marker.exists():
        time.sleep(0.1)
    if not marker.exists():
        proc.kill()
        raise AssertionError(f"the job never reached step {HOLD_STEP}:\n{proc.communicate()[0][-3000:]}")


def _check_resumed(
    sweep, proc: subprocess.Popen, uninterrupted: dict, flat, strict: bool = True
) -> list[dict]:
    output = proc.communicate(timeout=600)[0]
    assert proc.returncode == 0, output[-4000:]
    run_dir = sweep / "experiment=single_expert"
    metrics = read_metrics(run_dir)
    assert flat({k: metrics[k] for k in FIGURES}) == pytest.approx(uninterrupted, rel=1e-6, nan_ok=True)
    attempts = json.loads((run_dir / "attempts.json").read_text())
    assert len(attempts) >= 2, attempts
    assert attempts[-1]["outcome"] == "finished" and "preempted" in [a["outcome"] for a in attempts]
    # the batch held at runs, then last.ckpt is saved: the next attempt resumes from the step after it
    resumed = [a for a in attempts if a.get("resumed_step") == HOLD_STEP + 1]
    assert resumed and resumed[0]["resumed_from"].endswith("last.ckpt"), attempts
    if strict:  # one signal, one requeue
        assert [a["outcome"] for a in attempts] == ["preempted", "finished"]
    return attempts


def test_scancel_usr1_requeues_and_the_job_resumes_to_the_uninterrupted_result(
    slurm_cluster, tmp_path, uninterrupted, flat
):
    sweep, marker = tmp_path / "sweep", tmp_path / "held"
    proc = _start(sweep, marker)
    _wait_for(marker, proc)
    job = slurm_cluster.squeue("-o", "%i").split()
    assert len(job) == 1, job
    subprocess.run(["scancel", "--signal=USR1", job[0]], check=True)
    _check_resumed(sweep, proc, uninterrupted, flat)
    # the same SLURM job id ran twice: submitit's log folder holds one job
    assert [p.name for p in (sweep / ".submitit").iterdir() if p.is_dir()] == [job[0]]


def test_the_time_limit_signal_requeues_and_the_job_resumes_to_the_uninterrupted_result(
    slurm_cluster, tmp_path, uninterrupted, flat
):
    # a 2-minute limit; SLURM signals (submitit: USR2) signal_delay_s = 70 s before it, ~50 s after the start
    # (slurmctld checks time limits every ~30 s); the job holds at step 3 until then. An attempt signalled again
    # (still starting, or the resumed one) is requeued again (max_num_timeout) and the run still ends at the
    # uninterrupted result.
    sweep, marker = tmp_path / "sweep", tmp_path / "held"
    limit = [
        "hydra.launcher.timeout_min=2",
        "hydra.launcher.signal_delay_s=70",
        "hydra.launcher.max_num_timeout=5",
    ]
    proc = _start(sweep, marker, *limit)
    _wait_for(marker, proc, timeout_s=400)
    attempts = _check_resumed(sweep, proc, uninterrupted, flat, strict=False)
    script = next((sweep / ".submitit").rglob("*_submission.sh")).read_text()
    assert "#SBATCH --signal=USR2@70" in script and "#SBATCH --time=2" in script
    logs = "\n".join(p.read_text() for p in (sweep / ".submitit").rglob("*_log.*"))
    assert "SIGUSR2" in logs, logs[-3000:]
    assert all(a["outcome"] in ("preempted", "finished") for a in attempts)

"""``moedrive study --launcher slurm`` through a real slurmctld: the same report as ``--launcher joblib``.

The tiniest study that still goes every step (2 variants x 2 seeds, 1 epoch on 100 samples, 10 held-out routes,
no extra taus, no reference policies): once with the joblib launcher (the default), once with its four fits
submitted through sbatch. The second study starts from a copy of the first one's recorded demonstrations (the
recording is the same code under both launchers; only the training stage goes through the launcher). Every
number of the two reports must be equal; only timings, folders and the launcher's name may differ.
"""

from __future__ import annotations

import json
import math
import re
import shutil
import time

import pytest

from moedrive.study.cli import main

ARGS = [
    "--seeds", "0,1", "--variants", "single_expert,geminus", "--epochs", "1", "--max-samples", "100",
    "--train-routes-per-type", "2", "--val-routes-per-type", "1", "--routes-per-type", "1", "--taus", "",
    "--workers", "2", "--resamples", "99", "--bins", "3", "--no-references",
    "--allow-collapse",  # a 1-epoch GEMINUS's router is near-uniform: the Global Expert drives nearly every frame
]  # fmt: skip
#: the one-node test cluster (tests/slurm/conftest.py): partition debug, no GPU, one CPU and 2 GB per job
ON_CLUSTER = [
    "hydra.launcher.partition=debug", "hydra.launcher.gpus_per_node=0", "hydra.launcher.cpus_per_task=1",
    "hydra.launcher.mem_gb=2", "hydra.launcher.timeout_min=15",
]  # fmt: skip
#: report keys that name folders, time or the launcher, never a figure
NOT_FIGURES = {"runs", "settings.launcher", "settings.out", "settings.fit_overrides", "settings.timings_s"}


def _figures(node, prefix: str = "") -> dict:
    """The report flattened to one level (lists by index), without :data:`NOT_FIGURES`; None becomes NaN."""
    if prefix.rstrip(".") in NOT_FIGURES:
        return {}
    if isinstance(node, dict):
        items = node.items()
    elif isinstance(node, list):
        items = enumerate(node)
    else:
        return {prefix.rstrip("."): math.nan if node is None else node}
    out: dict = {}
    for key, value in items:
        out.update(_figures(value, f"{prefix}{key}."))
    return out


def test_study_through_sbatch_equals_the_joblib_one(slurm_cluster, tmp_path, capsys):
    local, slurm = tmp_path / "joblib", tmp_path / "slurm"
    started = time.monotonic()
    assert main(["--out", str(local), *ARGS]) == 0
    local_s = time.monotonic() - started
    shutil.copytree(local / "data", slurm / "data")  # complete clips are kept: the recording is not redone
    capsys.readouterr()

    started = time.monotonic()
    overrides = [x for o in ON_CLUSTER for x in ("--fit-override", o)]
    assert main(["--out", str(slurm), *ARGS, "--launcher", "slurm", *overrides]) == 0
    slurm_s = time.monotonic() - started
    out = capsys.readouterr().out
    assert "+launcher=slurm" in out and "hydra.launcher.partition=debug" in out

    # the four fits went through sbatch: submitit's folder holds one result per SLURM job id, one per run
    results = sorted((slurm / "runs" / "e1" / ".submitit").glob("*/*_result.pkl"))
    assert len(results) == 4, [str(p) for p in results]
    job_ids = {p.parent.name for p in results}  # one array job: ARRAYID_TASK
    assert len(job_ids) == 4 and all(re.fullmatch(r"\d+_\d", j) for j in job_ids), job_ids
    assert not (local / "runs" / "e1" / ".submitit").exists() and (local / "runs" / "e1").is_dir()
    ctld_log = (slurm_cluster.root / "log" / "slurmctld.log").read_text(errors="replace")
    for job_id in job_ids:  # slurmctld ran each of them to exit status 0
        assert re.search(rf"_job_complete: JobId={job_id}\(\d+\) WEXITSTATUS 0", ctld_log), job_id

    reports = {
        name: json.loads((d / "report.json").read_text()) for name, d in (("joblib", local), ("slurm", slurm))
    }
    assert reports["joblib"]["settings"]["launcher"] == "joblib"
    assert reports["slurm"]["settings"]["launcher"] == "slurm"
    assert sorted(reports["slurm"]["runs"]) == sorted(reports["joblib"]["runs"])
    assert len(reports["slurm"]["runs"]) == 4
    figures = {name: _figures(r) for name, r in reports.items()}
    assert set(figures["slurm"]) == set(figures["joblib"])
    numbers = {
        k: v for k, v in figures["joblib"].items() if isinstance(v, (int, float)) and not isinstance(v, bool)
    }
    assert any(k.startswith("variants.geminus.driving_score.") for k in numbers)
    assert any(k.startswith("pairs.geminus-single_expert.") for k in numbers)
    assert any(k.startswith("contrasts.") for k in numbers)
    assert any(k.startswith("open_loop.") for k in numbers) and any(
        k.startswith("uncertainty.") for k in numbers
    )
    for key, value in figures["joblib"].items():
        other = figures["slurm"][key]
        if key in numbers:
            assert other == pytest.approx(value, rel=1e-9, abs=1e-12, nan_ok=True), key
        else:
            assert other == value, key
    print(f"[slurm] tiny study: joblib {local_s:.0f} s, through sbatch {slurm_s:.0f} s")

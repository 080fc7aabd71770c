"""``moedrive fit -m ... +launcher=slurm`` through a real slurmctld: the same folders and table as the local run."""

from __future__ import annotations

import json
import time

import pytest

from moedrive.testing import QUIET, read_metrics, run_moedrive

TINY = [
    "data=synthetic",
    "data.dataset.num_samples={train:64,val:32,test:32}",
    "trainer.max_epochs=1",
    *QUIET,
]
TINY += ["trainer.deterministic=true"]
#: the one-node test cluster: partition debug, no GPU, one CPU and 2 GB per job
ON_CLUSTER = [
    "+launcher=slurm", "hydra.launcher.partition=debug", "hydra.launcher.gpus_per_node=0",
    "hydra.launcher.cpus_per_task=1", "hydra.launcher.mem_gb=2", "hydra.launcher.timeout_min=10",
]  # fmt: skip
JOBS = ["experiment=geminus,seed=0", "experiment=geminus,seed=1"]
JOBS += ["experiment=single_expert,seed=0", "experiment=single_expert,seed=1"]


def _figures(run_dir, flat) -> dict:
    metrics = read_metrics(run_dir)
    return flat(
        {k: metrics[k] for k in ("l2", "l2_avg", "router_accuracy", "expert_utilization", "num_samples")}
    )


def test_multirun_through_sbatch_equals_the_local_launcher(slurm_cluster, tmp_path, flat):
    sweep = ["-m", "experiment=single_expert,geminus", "seed=0,1", *TINY]
    started = time.monotonic()
    result = run_moedrive("fit", *sweep, f"hydra.sweep.dir={tmp_path / 'slurm'}", *ON_CLUSTER)
    slurm_s = time.monotonic() - started
    run_moedrive("fit", *sweep, f"hydra.sweep.dir={tmp_path / 'local'}")
    slurm, local = tmp_path / "slurm", tmp_path / "local"

    # four jobs went through sbatch: submitit's folder holds one result per SLURM job id
    results = sorted((slurm / ".submitit").glob("*/*_result.pkl"))
    assert len(results) == 4, [p.name for p in results]
    assert len({p.parent.name for p in results}) == 4  # four job ids
    assert "ablation table" in result.stdout

    folders = sorted(p.name for p in slurm.iterdir() if p.is_dir() and not p.name.startswith("."))
    assert folders == sorted(p.name for p in local.iterdir() if p.is_dir() and not p.name.startswith("."))
    assert folders == sorted(JOBS)
    for name in folders:
        assert _figures(slurm / name, flat) == pytest.approx(
            _figures(local / name, flat), rel=1e-6, nan_ok=True
        ), name
        assert (slurm / name / "checkpoints" / "last.ckpt").is_file()
        attempts = json.loads((slurm / name / "attempts.json").read_text())
        assert attempts[-1]["outcome"] == "finished"

    table = {
        k: json.loads((d / "ablation.json").read_text()) for k, d in (("slurm", slurm), ("local", local))
    }
    assert table["slurm"]["swept_keys"] == table["local"]["swept_keys"] == ["experiment", "seed"]
    rows = {k: {r["_dir"]: r["l2_avg"] for r in t["runs"]} for k, t in table.items()}
    assert rows["slurm"] == pytest.approx(rows["local"], rel=1e-6, nan_ok=True) and len(rows["slurm"]) == 4
    assert (slurm / "ablation.md").read_text().count("| experiment=") == 4
    print(f"[slurm] 4-job multirun through sbatch: {slurm_s:.1f} s")

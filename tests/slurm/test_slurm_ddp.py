"""``trainer=ddp_cpu`` as 2 SLURM tasks (srun through submitit): Lightning takes the ranks from SLURM."""

from __future__ import annotations

import json
import os
import textwrap

import pytest

from moedrive.testing import QUIET, read_metrics, run_moedrive

ARGS = [
    "experiment=single_expert", "data=synthetic", "data.dataset.num_samples={train:64,val:32,test:32}",
    "trainer=ddp_cpu", "trainer.devices=2", "trainer.max_epochs=1", "trainer.deterministic=true", *QUIET,
]  # fmt: skip
ON_CLUSTER = [
    "+launcher=slurm", "hydra.launcher.partition=debug", "hydra.launcher.gpus_per_node=0",
    "hydra.launcher.tasks_per_node=2", "hydra.launcher.cpus_per_task=1", "hydra.launcher.mem_gb=4",
]  # fmt: skip
PROBE = '''
import json, os
from pathlib import Path
import lightning as L


class RankProbe(L.Callback):
    """Writes <folder>/rank<N>.json: the rank, world size and cluster environment Lightning chose."""

    def __init__(self, folder):
        self.folder = Path(folder)

    def on_fit_start(self, trainer, pl_module):
        env = trainer.strategy.cluster_environment
        record = {"global_rank": trainer.global_rank, "world_size": trainer.world_size,
                  "environment": type(env).__name__, "slurm_procid": os.environ.get("SLURM_PROCID"),
                  "pid": os.getpid()}
        self.folder.mkdir(parents=True, exist_ok=True)
        (self.folder / f"rank{trainer.global_rank}.json").write_text(json.dumps(record))
'''


@pytest.fixture
def probe(tmp_path, monkeypatch):
    (tmp_path / "moedrive_rank_probe.py").write_text(textwrap.dedent(PROBE))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")]))

    def overrides(folder) -> list[str]:
        return [
            "+callbacks.probe._target_=moedrive_rank_probe.RankProbe",
            f"+callbacks.probe.folder={folder}",
        ]

    return overrides


def _ranks(folder) -> list[dict]:
    return [json.loads((folder / f"rank{r}.json").read_text()) for r in (0, 1)]


def test_ddp_cpu_as_two_srun_tasks_equals_ddp_cpu_without_slurm(slurm_cluster, tmp_path, probe, flat):
    sweep = tmp_path / "slurm"
    run_moedrive(
        "fit", "-m", *ARGS, *ON_CLUSTER, *probe(tmp_path / "ranks_slurm"), f"hydra.sweep.dir={sweep}"
    )
    local = tmp_path / "local"
    assert not {k for k in os.environ if k.startswith("SLURM_")} - {"SLURM_CONF"}  # not inside a job here
    run_moedrive("fit", *ARGS, *probe(tmp_path / "ranks_local"), f"hydra.run.dir={local}")

    on_slurm, without = _ranks(tmp_path / "ranks_slurm"), _ranks(tmp_path / "ranks_local")
    assert [r["environment"] for r in on_slurm] == ["SLURMEnvironment"] * 2
    assert [r["slurm_procid"] for r in on_slurm] == ["0", "1"]  # the ranks are SLURM's tasks
    assert [r["world_size"] for r in on_slurm] == [2, 2] and on_slurm[0]["pid"] != on_slurm[1]["pid"]
    assert [r["environment"] for r in without] == ["LightningEnvironment"] * 2
    assert [r["world_size"] for r in without] == [2, 2]

    slurm_metrics, local_metrics = read_metrics(sweep / "experiment=single_expert"), read_metrics(local)
    keys = ("l2", "l2_avg", "global_step", "num_samples")
    assert flat({k: slurm_metrics[k] for k in keys}) == pytest.approx(
        flat({k: local_metrics[k] for k in keys}), rel=1e-6
    )

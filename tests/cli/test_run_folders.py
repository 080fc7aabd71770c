"""Run folders of single runs and sweeps, resume only of the same run, evaluation from a checkpoint's own
config: through the command line (``moedrive.cli.main.main`` in this process: the folders and files are the
point, not the process), plus the naming rules as units."""

from __future__ import annotations

import json

import pytest
import torch

from moedrive.cli.run_config import (
    MAX_NAME,
    RunConfigError,
    apply_checkpoint_config,
    config_differences,
    folder_name,
    name_excluded_keys,
    resume_decision,
    swept_keys,
)
from moedrive.testing import QUIET, moedrive_in_process, read_metrics

TINY = [
    "data=synthetic",
    "data.dataset.num_samples={train:64,val:32,test:32}",
    "trainer.max_epochs=1",
    *QUIET,
]


# -- naming rules -----------------------------------------------------------------------------------------
def test_swept_keys_are_the_overrides_with_several_values():
    overrides = ["experiment=geminus", "seed=0,1", "optimizer.lr=range(1,3)", "data=synthetic", "hydra.x=1,2"]
    assert swept_keys(overrides) == ["seed", "optimizer.lr"]


def test_single_run_names_leave_out_base_and_result_neutral_keys():
    overrides = ["experiment=geminus", "data=synthetic", "seed=1", "trainer.max_epochs=9", "resume=false"]
    excluded = name_excluded_keys(overrides, multirun=False)
    assert {"experiment", "data", "trainer.max_epochs", "resume", "command"} <= set(excluded)
    assert "seed" not in excluded  # a seed makes another run
    assert "data.dataset.num_samples" not in name_excluded_keys(["data.dataset.num_samples=3"], False)


def test_multirun_jobs_are_named_by_the_swept_keys_only():
    excluded = name_excluded_keys(["experiment=geminus", "seed=0,1", "optimizer.lr=0.1"], multirun=True)
    assert "optimizer.lr" in excluded and "experiment" in excluded and "seed" not in excluded


def test_folder_names_are_flat_and_long_ones_get_a_hash():
    assert folder_name("experiment=geminus", "model/router=topk,seed=1") == (
        "experiment=geminus,model.router=topk,seed=1"
    )
    long_a = folder_name(
        "experiment=geminus", "data.dataset.num_samples={train:64,val:32,test:32}," + "x" * 80
    )
    long_b = folder_name(
        "experiment=geminus", "data.dataset.num_samples={train:64,val:32,test:32}," + "y" * 80
    )
    assert len(long_a) <= MAX_NAME and long_a != long_b and long_a.startswith("experiment=geminus,data")
    assert ":" not in long_a and "/" not in long_a


def test_config_differences_ignore_result_neutral_keys():
    old = {"seed": 0, "trainer": {"max_epochs": 1, "precision": 32}, "model": {"router": {"tau": 0.5}}}
    new = {"seed": 0, "trainer": {"max_epochs": 5, "precision": 32}, "model": {"router": {"tau": 0.3}}}
    assert config_differences(old, new) == [("model.router.tau", 0.5, 0.3)]


def test_resume_decision(tmp_path):
    (tmp_path / "checkpoints").mkdir()
    assert resume_decision(tmp_path, {"seed": 0}, resume=True) is None  # nothing to resume
    (tmp_path / "checkpoints" / "last.ckpt").write_bytes(b"x")
    with pytest.raises(RunConfigError, match="no config.yaml"):
        resume_decision(tmp_path, {"seed": 0}, resume=True)
    (tmp_path / "config.yaml").write_text("seed: 0\ntrainer:\n  max_epochs: 1\n")
    assert resume_decision(tmp_path, {"seed": 0, "trainer": {"max_epochs": 3}}, True) == (
        tmp_path / "checkpoints" / "last.ckpt"
    )
    with pytest.raises(RunConfigError, match=r"seed: 0 -> 1.*resume=false"):
        resume_decision(tmp_path, {"seed": 1, "trainer": {"max_epochs": 1}}, True)
    assert resume_decision(tmp_path, {"seed": 1}, resume=False) is None


def test_checkpoint_config_is_the_base_and_dotted_overrides_apply_on_top():
    from omegaconf import OmegaConf

    saved = {"model": {"router": {"name": "dual_aware", "tau": 0.5}}, "seed": 7, "experiment_name": "geminus"}
    composed = OmegaConf.create(
        {"model": {"router": {"name": "single"}}, "seed": 0, "experiment_name": "x", "trainer": {"a": 1}}
    )
    out = apply_checkpoint_config(composed, {"config": saved}, ["model.router.tau=0.3"], "c.ckpt")
    assert out.model.router.name == "dual_aware" and out.model.router.tau == 0.3
    assert out.seed == 7 and out.experiment_name == "geminus" and out.trainer.a == 1
    with pytest.raises(RunConfigError, match=r"model.router.name: 'dual_aware' -> 'single'"):
        apply_checkpoint_config(composed, {"config": saved}, ["model/router=single"], "c.ckpt")


# -- as a user runs them ----------------------------------------------------------------------------------
def test_two_sweeps_into_one_folder_train_their_own_runs(tmp_path):
    sweep = tmp_path / "sweep"
    moedrive_in_process("fit", "-m", "experiment=geminus", "seed=0,1", *TINY, f"hydra.sweep.dir={sweep}")
    seeds = [read_metrics(sweep / f"experiment=geminus,seed={s}") for s in (0, 1)]
    assert seeds[0]["l2_avg"] != seeds[1]["l2_avg"]  # two trained runs, not one resumed twice
    first = json.loads((sweep / "ablation.json").read_text())
    assert first["swept_keys"] == ["seed"] and len(first["runs"]) == 2
    assert [g["n"] for g in first["seed_groups"]] == [2]
    mean = first["seed_groups"][0]["l2_avg"]["mean"]
    assert mean == pytest.approx((seeds[0]["l2_avg"] + seeds[1]["l2_avg"]) / 2)

    result = moedrive_in_process(
        "fit", "-m", "experiment=single_expert", "optimizer.lr=0.001,0.003", *TINY, f"hydra.sweep.dir={sweep}"
    )
    assert "resuming" not in result.stdout + result.stderr
    second = json.loads((sweep / "ablation.json").read_text())
    assert second["swept_keys"] == ["optimizer.lr"]
    assert sorted(r["_dir"] for r in second["runs"]) == [
        "experiment=single_expert,optimizer.lr=0.001",
        "experiment=single_expert,optimizer.lr=0.003",
    ]
    assert second["sweep_id"] != first["sweep_id"]
    assert {r["overrides"]["optimizer.lr"] for r in second["runs"]} == {"0.001", "0.003"}
    for row in second["runs"]:
        assert row["global_step"] == 2  # 64 samples / batch 32: a full epoch trained, nothing resumed
    assert "| optimizer.lr |" in (sweep / "ablation.md").read_text().replace(" | L2", " |")


def test_resume_refuses_another_config_and_evaluation_uses_the_checkpoints(tmp_path):
    run_dir = tmp_path / "run"
    moedrive_in_process("fit", "experiment=single_expert", *TINY, f"hydra.run.dir={run_dir}")
    saved_config = (run_dir / "config.yaml").read_text()
    refused = moedrive_in_process(
        "fit", "experiment=single_expert", *TINY, "seed=5", f"hydra.run.dir={run_dir}", check=False
    )
    assert refused.returncode == 2 and "seed: 0 -> 5" in refused.stderr and "resume=false" in refused.stderr
    assert (run_dir / "config.yaml").read_text() == saved_config  # left as it was

    checkpoint = torch.load(run_dir / "checkpoints" / "last.ckpt", weights_only=True, map_location="cpu")
    assert checkpoint["moedrive"]["config"]["experiment_name"] == "single_expert"

    # no experiment=: the checkpoint's own config (SingleExpert, its data sizes) is the base
    out = moedrive_in_process(
        "test", f"ckpt_path={run_dir}/checkpoints/last.ckpt", *QUIET, cwd=tmp_path
    )  # fmt: skip
    test_dir = tmp_path / "outputs" / "test" / "single_expert_synthetic,run"  # named by the checkpoint's run
    assert str(test_dir) in out.stdout
    metrics = json.loads(next(test_dir.glob("metrics*.json")).read_text())
    assert metrics["experiment"] == "single_expert" and list(metrics["expert_utilization"]) == ["global"]
    assert metrics["num_samples"] == 32  # the checkpoint's data.dataset.num_samples.test

    mismatch = moedrive_in_process(
        "test", "experiment=geminus", f"ckpt_path={run_dir}/checkpoints/last.ckpt", cwd=tmp_path, check=False
    )
    assert mismatch.returncode == 2 and "model.router.name: 'single' -> 'dual_aware'" in mismatch.stderr


def test_paths_with_run_folder_characters_reach_hydra_quoted(tmp_path):
    sweep = tmp_path / "s"
    moedrive_in_process(
        "fit", "-m", "experiment=single_expert", "seed=3,4", *TINY, f"hydra.sweep.dir={sweep}"
    )
    ckpt = sweep / "experiment=single_expert,seed=3" / "checkpoints" / "last.ckpt"
    assert ckpt.is_file()
    out = moedrive_in_process("test", "data=synthetic", f"ckpt_path={ckpt}", *QUIET, cwd=tmp_path)
    assert "test done" in out.stdout
    # the two seeds' evaluations live in two folders, named by their checkpoint's run (they were one folder)
    other = sweep / "experiment=single_expert,seed=4" / "checkpoints" / "last.ckpt"
    moedrive_in_process("test", "data=synthetic", f"ckpt_path={other}", *QUIET, cwd=tmp_path)
    tested = {}
    for seed in (3, 4):
        folder = tmp_path / "outputs" / "test" / f"single_expert_synthetic,seed={seed}"
        tested[seed] = json.loads(next(folder.glob("metrics*.json")).read_text())
    assert tested[3]["ckpt_path"] == str(ckpt) and tested[4]["ckpt_path"] == str(other)


def test_evaluation_folder_names_come_from_the_checkpoints_run():
    from moedrive.cli.run_config import checkpoint_run_name

    record = {"config": {"experiment_name": "geminus", "data": {"dataset": {"name": "synthetic"}}}}
    assert checkpoint_run_name(record) == "geminus_synthetic"
    sweep_job = "multirun/fit/synthetic/experiment=geminus,seed=1/checkpoints/last.ckpt"
    assert checkpoint_run_name(record, sweep_job) == "geminus_synthetic,seed=1"
    single = "outputs/fit/geminus_synthetic,model.router.tau=0.3/checkpoints/best.ckpt"
    assert checkpoint_run_name(record, single) == "geminus_synthetic,model.router.tau=0.3"
    assert (
        checkpoint_run_name(record, "outputs/fit/geminus_synthetic/checkpoints/last.ckpt")
        == "geminus_synthetic"
    )
    assert checkpoint_run_name(record, "/tmp/my_run/checkpoints/last.ckpt") == "geminus_synthetic,my_run"
    assert checkpoint_run_name(record, "/tmp/exported.ckpt") == "geminus_synthetic"


def test_evaluation_needs_no_imagenet_file_the_checkpoint_has_every_weight(tmp_path):
    """A run started from a local ImageNet file evaluates after that file is gone (weights come from the ckpt)."""
    import timm

    weights = tmp_path / "backbone.pth"
    torch.save(timm.create_model("test_resnet", num_classes=256).state_dict(), weights)
    run_dir = tmp_path / "run"
    pretrained = ["model.image_encoder.pretrained=true", f"model.image_encoder.weights_path={weights}"]
    moedrive_in_process("fit", "experiment=single_expert", *TINY, *pretrained, f"hydra.run.dir={run_dir}")
    weights.unlink()
    out = moedrive_in_process("test", f"ckpt_path={run_dir}/checkpoints/last.ckpt", *QUIET, cwd=tmp_path)
    assert "test done" in out.stdout
    refused = moedrive_in_process(
        "fit", "experiment=single_expert", *TINY, *pretrained, cwd=tmp_path, check=False
    )
    assert refused.returncode == 2 and str(weights) in refused.stderr  # a fresh fit does need the file


def test_a_failed_job_is_one_marked_row_and_the_multirun_exits_nonzero(tmp_path):
    sweep = tmp_path / "sweep"
    result = moedrive_in_process(
        "fit", "-m", "experiment=single_expert", "data.batch_size=16,0", f"hydra.sweep.dir={sweep}", *TINY,
        check=False,
    )  # fmt: skip
    assert result.returncode == 1, result.stderr[-2000:]
    good, bad = (
        sweep / "experiment=single_expert,data.batch_size=16",
        sweep / "experiment=single_expert,data.batch_size=0",
    )
    assert read_metrics(good)["l2_avg"] > 0 and not (bad / "metrics.json").exists()
    failed = json.loads((bad / "failed.json").read_text())
    assert failed["status"] == "failed" and failed["error"] == "data.batch_size=0: must be a positive integer"
    report = json.loads((sweep / "ablation.json").read_text())
    rows = {r["_dir"]: r for r in report["runs"]}
    assert set(rows) == {good.name, bad.name}
    assert rows[good.name]["l2_avg"] == read_metrics(good)["l2_avg"] and rows[bad.name]["status"] == "failed"
    table = (sweep / "ablation.md").read_text()
    assert "2 runs, 1 failed" in table
    bad_row = next(line for line in table.splitlines() if line.startswith(f"| {bad.name} |"))
    assert bad_row.endswith("| failed: data.batch_size=0: must be a positive integer |")
    good_row = next(line for line in table.splitlines() if line.startswith(f"| {good.name} |"))
    assert f"{read_metrics(good)['l2_avg']:.3f}" in good_row and good_row.endswith("| ok |")
    assert f"job {bad.name} failed: data.batch_size=0" in result.stderr


def test_the_objective_is_the_monitored_metric():
    from moedrive.cli.callbacks import objective

    assert objective({"l2_avg": 1.5, "router_accuracy": 0.2}, "val/l2_avg") == 1.5
    assert objective({"l2_avg": 1.5, "router_accuracy": 0.2}, "val/router_accuracy") == 0.2
    assert objective(None, "val/l2_avg") is None and objective({"l2_avg": None}, "val/l2_avg") is None


def test_optuna_minimises_the_fits_monitored_metric(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_optuna_sweeper", reason="hydra-optuna-sweeper not installed")
    import yaml

    sweep = tmp_path / "optuna"
    result = moedrive_in_process(
        "fit", "-m", "experiment=geminus", "optimizer.lr=interval(1e-4,1e-2)", "hydra/sweeper=optuna",
        "hydra.sweeper.n_trials=3", "hydra.sweeper.sampler.seed=0", f"hydra.sweep.dir={sweep}", *TINY,
    )  # fmt: skip
    trials = sorted(p.parent for p in sweep.glob("*/metrics.json"))
    assert len(trials) == 3
    values = {read_metrics(t)["l2_avg"]: t for t in trials}
    best = yaml.safe_load((sweep / "optimization_results.yaml").read_text())
    assert best["best_value"] == pytest.approx(min(values))  # what each fit returned: its val/l2_avg
    lr = float(values[min(values)].name.rpartition("optimizer.lr=")[2])
    assert best["best_params"]["optimizer.lr"] == pytest.approx(lr) and 1e-4 <= lr <= 1e-2
    assert "Best value" in result.stdout + result.stderr
    assert len(json.loads((sweep / "ablation.json").read_text())["runs"]) == 3


def test_the_shipped_optuna_example_composes_lr_and_tau(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_optuna_sweeper", reason="hydra-optuna-sweeper not installed")
    from moedrive.cli.composition import compose
    from moedrive.cli.config_groups import register_parts_with_hydra

    register_parts_with_hydra()
    cfg = compose(["+sweep=optuna_lr_tau", "experiment=geminus", "data=synthetic"])
    sweeper = cfg.hydra.sweeper
    assert sweeper._target_.endswith("OptunaSweeper") and sweeper.direction == "minimize"
    assert dict(sweeper.params) == {
        "optimizer.lr": "tag(log, interval(1e-4, 1e-2))",
        "model.router.tau": "interval(0.1, 0.9)",
    }


def test_a_finished_fit_rerun_with_another_logger_says_already_finished(tmp_path):
    run = tmp_path / "run"
    moedrive_in_process("fit", "experiment=single_expert", f"hydra.run.dir={run}", *TINY)
    before = read_metrics(run)
    last = run / "checkpoints" / "last.ckpt"
    stamp = last.stat().st_mtime_ns

    again = moedrive_in_process(
        "fit", "experiment=single_expert", f"hydra.run.dir={run}", "logger=none", *TINY
    )
    out = again.stdout + again.stderr
    said = [line for line in out.splitlines() if "already finished" in line]
    assert said == [
        f"[moedrive] {run} already finished (epoch 1, step {before['global_step']}): nothing to train, "
        "metrics.json kept (raise trainer.max_epochs to train longer, or resume=false to start again)"
    ]
    assert "resuming from" not in out and "fit done" not in out
    assert last.stat().st_mtime_ns == stamp
    after = read_metrics(run)
    assert {k: after[k] for k in ("l2", "l2_avg", "global_step")} == {
        k: before[k] for k in ("l2", "l2_avg", "global_step")
    }
    # a longer run is not finished: it resumes and trains the second epoch
    longer = moedrive_in_process(
        "fit", "experiment=single_expert", f"hydra.run.dir={run}", *TINY, "trainer.max_epochs=2"
    )
    assert "resuming from" in longer.stdout + longer.stderr
    assert read_metrics(run)["global_step"] == 2 * before["global_step"]


def test_a_sweep_id_hydra_would_read_as_a_number_reaches_the_jobs_unchanged(monkeypatch):
    import uuid

    from hydra.core.override_parser.overrides_parser import OverridesParser

    from moedrive.cli.composition import naming_overrides
    from moedrive.cli.run_config import SWEEP_ID_ENV

    monkeypatch.delenv(SWEEP_ID_ENV, raising=False)
    monkeypatch.setattr(uuid, "uuid4", lambda: uuid.UUID("5e123456789012345678901234567890"))
    (env_set,) = [o for o in naming_overrides(["seed=0,1"], multirun=True) if SWEEP_ID_ENV in o]
    parsed = OverridesParser.create().parse_override(env_set).value()
    # unquoted, Hydra made this id the float inf: the jobs' id differed and the sweep lost its table
    assert parsed == "5e1234567890" == __import__("os").environ[SWEEP_ID_ENV]


def test_a_sweep_whose_jobs_carry_another_id_fails_in_one_line(tmp_path, monkeypatch, capsys):
    from omegaconf import OmegaConf

    from moedrive.cli.callbacks import AblationTable, sweep_failures
    from moedrive.cli.run_config import SWEEP_ID_ENV

    job = tmp_path / "seed=0"
    job.mkdir()
    (job / "metrics.json").write_text(json.dumps({"l2": {"1.0": 1.0}, "l2_avg": 1.0, "sweep_id": "other"}))
    config = OmegaConf.create(
        {"command": "fit", "hydra": {"sweep": {"dir": str(tmp_path)}, "overrides": {"task": ["seed=0,1"]}}}
    )
    monkeypatch.setenv(SWEEP_ID_ENV, "mine")
    callback = AblationTable()
    callback.on_multirun_start(config)
    callback.on_multirun_end(config)
    assert not (tmp_path / "ablation.json").exists()
    assert [f["error"] for f in sweep_failures()] == [
        f"no job under {tmp_path} carries this sweep's id mine (found: other)"
    ]
    assert "moedrive: error: no job under" in capsys.readouterr().err
    callback.on_multirun_start(config)  # the next sweep starts clean
    assert sweep_failures() == []

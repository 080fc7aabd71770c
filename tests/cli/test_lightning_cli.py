"""``moedrive-lightning``: Lightning's own CLI over moedrive's module and datamodule, typed, via the console script."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

pytestmark = pytest.mark.slow  # started first by the workers of `make test` (tests/conftest.py)


def _moedrive_lightning(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    script = Path(sys.executable).with_name("moedrive-lightning")
    command = (
        [str(script)] if script.exists() else [shutil.which("moedrive-lightning") or "moedrive-lightning"]
    )
    result = subprocess.run(
        [*command, *args], cwd=cwd, capture_output=True, text=True, timeout=600, env={**os.environ}
    )
    assert result.returncode == 0, (
        f"moedrive-lightning {' '.join(args)} failed:\n{result.stdout}\n{result.stderr}"
    )
    return result


def _lightning_in_process(*args: str, cwd: Path, capsys, monkeypatch) -> str:
    """``moedrive-lightning ARGS`` run by its ``main`` in this process (for the verbs whose subprocess is not the
    point: printing, help, evaluation); its stdout, after it exited 0 (``--help`` / ``--print_config`` exit)."""
    from moedrive.cli.lightning_cli import main

    monkeypatch.chdir(cwd)
    capsys.readouterr()
    try:
        main(list(args))
    except SystemExit as exc:
        assert exc.code in (0, None), f"moedrive-lightning {' '.join(args)} exited {exc.code}"
    return capsys.readouterr().out


def test_fit_with_a_config_file_through_the_console_script(tmp_path):
    config = {
        "trainer": {
            "max_epochs": 1,
            "limit_train_batches": 2,
            "limit_val_batches": 1,
            "enable_progress_bar": False,
            "enable_model_summary": False,
            "default_root_dir": str(tmp_path / "run"),
        },
        "model": {
            "image_encoder": {"name": "timm", "backbone": "test_resnet", "num_features": 64},
            "router": {"name": "dual_aware", "tau": 0.3},
            "experts": {"name": "gru", "hidden": 64, "join": [64]},
            "optimizer": {"lr": 1e-3},
        },
        "data": {
            "dataset": {"name": "synthetic", "num_samples": {"train": 32, "val": 16, "test": 16}},
            "batch_size": 8,
        },
    }
    path = tmp_path / "run.yaml"
    path.write_text(yaml.safe_dump(config))
    _moedrive_lightning("fit", "--config", str(path), cwd=tmp_path)

    checkpoints = sorted((tmp_path / "run").rglob("*.ckpt"))
    assert [c.name for c in checkpoints] == ["epoch=0-step=2.ckpt"]
    checkpoint = torch.load(checkpoints[0], weights_only=True, map_location="cpu")
    assert checkpoint["global_step"] == 2
    model = checkpoint["hyper_parameters"][
        "model"
    ]  # the plain dicts MoEDriveModule takes, as with `moedrive fit`
    assert type(model["router"]) is dict and model["router"]["tau"] == 0.3
    assert model["router"]["scenario_weight"] == 1.0  # the dataclass default filled in
    assert model["experts"]["hidden"] == 64 and checkpoint["hyper_parameters"]["optimizer"]["lr"] == 1e-3
    from moedrive.training.module import MoEDriveModule

    module = MoEDriveModule.load_from_checkpoint(checkpoints[0], weights_only=True, map_location="cpu")
    assert module.expert_names == [
        "global",
        "merging",
        "overtaking",
        "emergency_brake",
        "give_way",
        "traffic_sign",
    ]


def test_print_config_and_help_show_the_typed_router(tmp_path, capsys, monkeypatch):
    def run(*args: str) -> str:
        return _lightning_in_process(*args, cwd=tmp_path, capsys=capsys, monkeypatch=monkeypatch)

    text = run("fit", "--print_config")
    printed = yaml.safe_load(text)
    router = printed["model"]["router"]
    # under the router, each field with its type and default
    router_lines = text.split("  router:\n", 1)[1].split("  experts:\n", 1)[0].splitlines()
    assert [line.split("#")[1].strip() for line in router_lines if line.strip().startswith("tau:")] == [
        "float, default 0.5"
    ]
    assert any(line.split("#")[-1].strip() == "list[int], default [256]" for line in router_lines)
    (tmp_path / "printed.yaml").write_text(text)  # the commented config reads back as the same config
    again = run("fit", "--config", "printed.yaml", "--print_config")
    assert yaml.safe_load(again) == printed
    assert router["name"] == "dual_aware" and router["tau"] == 0.5 and router["scenario_weight"] == 1.0
    assert printed["model"]["experts"]["name"] == "gru" and printed["data"]["dataset"]["name"] == "synthetic"

    top = run("fit", "--help")
    assert "DualAwareConfig" in top and "TopkConfig" in top and "RandomRoutingConfig" in top  # plugins too
    router_help = " ".join(run("fit", "--model.router.help", "DualAwareConfig").split())
    assert "--model.router.tau TAU (type: float, default: 0.5)" in router_help
    assert "--model.router.scenario_weight SCENARIO_WEIGHT (type: float, default: 1.0)" in router_help


def test_ckpt_path_for_fit_validate_and_test_reads_the_checkpoints_hyperparameters(
    tmp_path, capsys, monkeypatch
):
    from moedrive.testing import QUIET, moedrive_in_process

    # a checkpoint of `moedrive fit` (its own hyperparameters layout: MoEDriveModule's model/loss/optimizer)
    run = tmp_path / "hydra_run"
    moedrive_in_process(
        "fit", "experiment=scenario_moe", "data=synthetic", "data.dataset.num_samples={train:32,val:16,test:16}",
        "data.batch_size=8", "trainer.max_epochs=1", f"hydra.run.dir={run}", *QUIET,
    )  # fmt: skip
    ckpt = run / "checkpoints" / "last.ckpt"
    trained = torch.load(ckpt, weights_only=True, map_location="cpu")
    data = ["--data.dataset.num_samples", "{train: 32, val: 16, test: 16}", "--data.batch_size", "8"]
    quiet = ["--trainer.enable_progress_bar", "false", "--trainer.enable_model_summary", "false"]
    for verb in ("validate", "test"):
        out = _lightning_in_process(
            verb, "--ckpt_path", str(ckpt), *data, *quiet, f"--trainer.default_root_dir={tmp_path / verb}",
            cwd=tmp_path, capsys=capsys, monkeypatch=monkeypatch,
        )  # fmt: skip
        prefix = {"validate": "val"}.get(verb, verb)
        assert f"{prefix}/l2_avg" in out  # the checkpoint's scenario_moe model was built and loaded
    config = yaml.safe_load(next((tmp_path / "test").rglob("config.yaml")).read_text())
    assert config["model"]["router"] == {**trained["hyper_parameters"]["model"]["router"]}
    assert config["model"]["experts"]["name"] == trained["hyper_parameters"]["model"]["experts"]["name"]

    # fit --ckpt_path resumes (through the console script, as a user resumes): Lightning restores the loops and
    # trains the second epoch on top
    root = tmp_path / "resumed"
    result = _moedrive_lightning(
        "fit", "--ckpt_path", str(ckpt), *data, *quiet, "--trainer.max_epochs", "2",
        f"--trainer.default_root_dir={root}", cwd=tmp_path,
    )  # fmt: skip
    assert "Restored all states from the checkpoint" in result.stdout + result.stderr
    (resumed,) = sorted(root.rglob("*.ckpt"))
    saved = torch.load(resumed, weights_only=True, map_location="cpu")
    assert resumed.name.startswith("epoch=1-") and saved["epoch"] == 1
    assert saved["global_step"] > trained["global_step"]

"""The LightningModule and DataModule also run under Lightning's own LightningCLI (typed constructor args)."""

from __future__ import annotations

import sys

import yaml
from lightning.pytorch.cli import LightningCLI

from moedrive.testing import tiny_model
from moedrive.training.datamodule import DrivingDataModule
from moedrive.training.module import MoEDriveModule


def test_fit_through_lightning_cli(tmp_path, monkeypatch):
    config = {
        "trainer": {
            "accelerator": "cpu",
            "max_epochs": 1,
            "limit_train_batches": 2,
            "limit_val_batches": 1,
            "logger": False,
            "enable_checkpointing": False,
            "enable_progress_bar": False,
            "default_root_dir": str(tmp_path),
        },
        "model": {
            "model": tiny_model({"name": "dual_aware", "tau": 0.4}),
            "optimizer": {"lr": 1e-3},
        },
        "data": {
            "dataset": {"name": "synthetic", "num_samples": {"train": 32, "val": 16, "test": 16}},
            "batch_size": 8,
            "num_workers": 0,
        },
    }
    path = tmp_path / "cli.yaml"
    path.write_text(yaml.safe_dump(config))
    monkeypatch.setattr(sys, "argv", ["lightning", "fit", "--config", str(path)])
    cli = LightningCLI(MoEDriveModule, DrivingDataModule, save_config_callback=None, run=True)
    assert cli.trainer.global_step == 2
    metrics = cli.model.last_metrics["val"]
    assert metrics["num_samples"] == 16 and metrics["tau"] == 0.4
    assert abs(sum(metrics["expert_utilization"].values()) - 1.0) < 1e-9

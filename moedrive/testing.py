"""Helpers for tests of moedrive and of plugins: tiny policy configs, random batches, a CLI runner."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import torch

TINY_IMAGE = {"name": "timm", "backbone": "test_resnet", "num_features": 64}
MEASUREMENT = {"name": "tcp_measurement"}


def tiny_model(router: dict[str, Any], experts: str | dict[str, Any] = "gru", **extra: Any) -> dict[str, Any]:
    """A small DrivingPolicy config (test_resnet backbone) for fast tests."""
    experts_node = {"name": experts} if isinstance(experts, str) else experts
    return {
        "image_encoder": dict(TINY_IMAGE),
        "measurement_encoder": dict(MEASUREMENT),
        "router": router,
        "experts": experts_node,
        **extra,
    }


def random_batch(batch_size: int = 4, height: int = 32, width: int = 64, teacher: bool = True, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    batch = {
        "image": torch.randint(0, 256, (batch_size, 3, height, width), dtype=torch.uint8, generator=g),
        "speed": torch.rand(batch_size, generator=g) * 8,
        "target_point": torch.randn(batch_size, 2, generator=g) * 5,
        "command": torch.eye(6)[torch.randint(0, 6, (batch_size,), generator=g)],
        "waypoints": torch.randn(batch_size, 4, 2, generator=g),
        "scenario": torch.randint(0, 5, (batch_size,), generator=g),
    }
    batch["scenario_multi"] = torch.nn.functional.one_hot(batch["scenario"], 5).bool()
    if teacher:
        batch["teacher_feature"] = torch.rand(batch_size, 1536, generator=g)
        batch["teacher_value"] = torch.rand(batch_size, 1, generator=g)
    return batch


# Small synthetic data for CLI runs (the defaults are 2000/400/400 samples).
SMALL_DATA = "data.dataset.num_samples={train:256,val:64,test:64}"
QUIET = ["trainer.enable_progress_bar=false", "trainer.log_every_n_steps=1"]


def run_moedrive(
    *args: str, cwd: Path | str | None = None, timeout: float = 600, check: bool = True, **popen: Any
):
    """Run the installed ``moedrive`` command in a subprocess (as a user would)."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "HYDRA_FULL_ERROR": "1"}
    cmd = [sys.executable, "-m", "moedrive.cli.main", *args]
    result = subprocess.run(
        cmd, cwd=cwd or os.getcwd(), env=env, capture_output=True, text=True, timeout=timeout, **popen
    )
    if check and result.returncode != 0:
        raise AssertionError(
            f"moedrive {' '.join(args)} failed ({result.returncode}):\n{result.stdout}\n{result.stderr}"
        )
    return result


def read_metrics(run_dir: Path) -> dict[str, Any]:
    return json.loads((Path(run_dir) / "metrics.json").read_text())

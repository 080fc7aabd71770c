"""``moedrive predict`` writes predictions.npz through the project's one atomic writer."""

from __future__ import annotations

import errno

import numpy as np
import pytest
import torch

from moedrive.cli.running import _save_predictions
from moedrive.runs import FileWriteError

BATCHES = [
    {"assignment": torch.tensor([0, 1, 1]), "waypoints": torch.arange(24.0).reshape(3, 4, 2)},
    {"assignment": torch.tensor([1]), "waypoints": torch.ones(1, 4, 2)},
]


def test_predictions_are_concatenated_and_counted(tmp_path):
    summary = _save_predictions(tmp_path, BATCHES, ["global", "merging"])
    saved = np.load(tmp_path / "predictions.npz")
    assert saved["assignment"].tolist() == [0, 1, 1, 1]
    assert saved["waypoints"].shape == (4, 4, 2) and saved["waypoints"][1, 0, 1] == 9.0
    assert saved["expert_names"].tolist() == ["global", "merging"]
    assert summary["num_samples"] == 4
    assert [p.name for p in tmp_path.iterdir()] == ["predictions.npz"]  # no temp file left


def test_a_full_disk_keeps_the_previous_predictions(tmp_path, monkeypatch):
    _save_predictions(tmp_path, BATCHES[:1], ["global", "merging"])
    before = (tmp_path / "predictions.npz").read_bytes()

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(np, "savez", full)
    with pytest.raises(FileWriteError, match="predictions.npz"):
        _save_predictions(tmp_path, BATCHES, ["global", "merging"])
    assert (tmp_path / "predictions.npz").read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["predictions.npz"]

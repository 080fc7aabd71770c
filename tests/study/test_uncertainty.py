"""The study's U(x) analysis on per-frame errors whose figures are known (no checkpoint, no data)."""

from __future__ import annotations

import numpy as np
import pytest

from moedrive.study.uncertainty import bin_errors, l2_per_subset

NAMES = ["global", "merging", "overtaking"]


def _frames(l2_rows, labels, u):
    return {
        "experts": NAMES,
        "clip": np.arange(len(labels)),
        "uncertainty": np.asarray(u, dtype=float),
        "l2": np.asarray(l2_rows, dtype=float),
        "top": np.asarray(labels),
        "label": np.asarray(labels),
    }


def test_each_experts_l2_on_each_subsets_frames_per_checkpoint_and_their_mean():
    # checkpoint a: two merging frames, one overtaking frame; checkpoint b: one merging frame
    a = _frames([[1.0, 0.5, 2.0], [3.0, 1.5, 4.0], [1.0, 3.0, 0.25]], [1, 1, 2], [0.1, 0.5, 0.9])
    b = _frames([[2.0, 1.0, 1.0]], [1], [0.3])
    out = l2_per_subset([a, b])
    assert out["subsets"] == ["merging", "overtaking"] and out["frames"] == {"merging": 3, "overtaking": 1}
    assert out["per_checkpoint"][0]["merging"] == {"global": 2.0, "merging": 1.0, "overtaking": 3.0}
    assert out["per_checkpoint"][0]["overtaking"] == {"global": 1.0, "merging": 3.0, "overtaking": 0.25}
    assert out["per_checkpoint"][1]["overtaking"] == {"global": None, "merging": None, "overtaking": None}
    assert out["mean"]["merging"] == {"global": 2.0, "merging": 1.0, "overtaking": 2.0}
    assert out["mean"]["overtaking"]["overtaking"] == pytest.approx(
        0.25
    )  # the checkpoint without frames skipped
    assert bin_errors([a, b], bins=2, n_resamples=9)["l2_per_subset"] == out


def test_the_report_shows_the_matrix_with_each_rows_best_in_bold():
    from moedrive.study.markdown import expert_subset_lines

    a = _frames([[1.0, 0.5, 2.0], [3.0, 1.5, 4.0], [1.0, 3.0, 0.25]], [1, 1, 2], [0.1, 0.5, 0.9])
    lines = expert_subset_lines({"l2_per_subset": l2_per_subset([a])})
    assert "| merging | 2 | 2.000 | **1.000** | 3.000 |" in lines
    assert "| overtaking | 1 | 1.000 | 3.000 | **0.250** |" in lines
    assert expert_subset_lines({"l2_per_subset": None}) == []


def test_the_report_names_each_experts_training_samples():
    from moedrive.study.markdown import expert_subset_lines

    a = _frames([[1.0, 0.5, 2.0]], [1], [0.1])
    counts = {"total": 400, "per_subset": {"merging": 100, "overtaking": 300}}
    lines = expert_subset_lines({"l2_per_subset": l2_per_subset([a]), "training_samples": counts})
    assert lines[-2] == (
        "Training samples per subset (each scene expert's; the Global Expert's: all 400): merging 100 (25%), "
        "overtaking 300 (75%)."
    )

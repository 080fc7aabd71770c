"""``moedrive bench``: the smoke run writes every target ratio, and the table/target machinery is right."""

from __future__ import annotations

import json
import math

import pytest

from moedrive.bench.formatting import format_markdown, format_table
from moedrive.bench.machine import describe_machine
from moedrive.bench.rows import Row
from moedrive.bench.suite_table import TARGETS, evaluate_targets
from moedrive.bench.timing import Timings, interleaved
from moedrive.testing import moedrive_in_process

pytestmark = pytest.mark.slow  # started first by the workers of `make test` (tests/conftest.py)

TARGET_KEYS = {
    "geminus_vs_single_latency_b1",
    "geminus_vs_single_latency_b1_small",
    "head_vs_gru_latency_b1",
    "geminus_vs_single_train_throughput",
    "loader_vs_decode_bound",
    "tau_sweep_vs_one_pass",
    "simulator_vs_planner_per_frame",
    "startup_peak_rss_mb",
    "startup_torch_imported",
    "cache_bytes_vs_jpeg_bytes",
    "cache_loader_vs_decode_bound",
    "cache_worker_rss_mb",
}
ABSOLUTE = {"startup_torch_imported"}  # a count: 0 is the goal


def test_bench_quick_writes_every_target_ratio(tmp_path):
    out = tmp_path / "bench.json"
    result = moedrive_in_process("bench", "--quick", "--clock", "cpu", "--out", str(out))  # ~30 s
    report = json.loads(out.read_text())
    assert set(TARGETS) == TARGET_KEYS
    for key in TARGET_KEYS:
        value = report[key]
        assert isinstance(value, float) and math.isfinite(value), (key, value)
        assert value > 0 or (key in ABSOLUTE and value == 0), (key, value)
        assert report["targets"][key]["ratio"] == value
        assert isinstance(report["targets"][key]["pass"], bool)
    assert report["failures"] == {}
    assert {"cpu", "usable_cores", "torch", "torch_threads", "clock"} <= set(report["machine"])
    suites = {row["suite"] for row in report["table"]}
    assert {"inference", "head", "train", "loader", "tau_sweep", "startup", "cache", "cache-format"} <= suites
    assert all(row["ratio"] > 0 for row in report["table"] if row["case"] != "torch imported")
    assert report["startup_torch_imported"] == 0.0  # --help, data index, b2d-score stay torch-free
    assert report["startup_peak_rss_mb"] < 150
    assert report["cache_bytes_vs_jpeg_bytes"] < 1.0  # JPEG at 256x900 vs the 1600x900 source
    assert "PASS" in result.stdout or "MISS" in result.stdout
    assert "Machine:" in result.stdout


def test_interleaved_rounds_and_ratio_of_medians():
    calls: list[str] = []
    timings = interleaved(
        {"a": lambda: calls.append("a"), "b": lambda: calls.append("b")}, rounds=4, warmup=1
    )
    assert calls == ["a", "b", "b", "a", "a", "b", "b", "a", "a", "b"]  # the order rotates every round
    assert all(len(v) == 4 for v in timings.seconds.values())
    fixed = Timings({"case": [2.0, 4.0, 30.0], "base": [1.0, 2.0, 10.0]})
    assert fixed.ratio("case", "base") == 2.0  # per-round ratios 2, 2, 3 -> median 2
    assert fixed.median("case") == 4.0


def test_targets_pass_and_miss_by_their_direction():
    def row(suite, setup, batch, case, ratio):
        return Row(suite, setup, batch, case, "base", 1.0, 1.0, "ms", ratio)

    rows = [
        row("inference", "paper 256x900", 1, "geminus", 1.04),
        row("inference", "embedded 64x128", 1, "geminus", 1.2),
        row("train", "embedded", 96, "geminus", 0.9),
    ]
    targets = evaluate_targets(rows)
    assert targets["geminus_vs_single_latency_b1"]["pass"] is True
    assert targets["geminus_vs_single_latency_b1_small"]["pass"] is False
    assert targets["geminus_vs_single_train_throughput"]["pass"] is True
    assert targets["loader_vs_decode_bound"]["ratio"] is None
    assert "geminus vs base" in format_table(rows)
    markdown = format_markdown(rows, targets, describe_machine())
    assert "| `geminus_vs_single_latency_b1` | 1.040 | <= 1.05 | PASS |" in markdown

"""The suite table: which suites ``moedrive bench`` has, which it runs by default, each one's time budget, and
the target every headline ratio is held against (CPU and GPU). The one place to add a suite or a target.

=============  =================================================================================================
``inference``  latency per frame of each ablation vs SingleExpert at batch 1 and 96, paper and embedded configs
``head``       router + chosen expert (encoders excluded) vs one plain TCP GRU decoder, batch 1 and 96
``train``      training samples/s (forward, losses, backward, Adam step) of each ablation vs SingleExpert
``loader``     Bench2Drive loader samples/s vs decoding + resizing the same JPEGs alone, same workers
``tau_sweep``  one routing pass + 11 thresholds vs one plain evaluation pass over the same loader
``startup``    peak RSS of ``--help``, ``data index``, ``b2d-score`` in fresh processes; torch imported or not
``cache``      frame-cache formats; the cache's bytes vs the source JPEGs; its loader vs its own decode bound
``closed_loop``  the embedded simulator's work per frame (render + physics) vs the planner it evaluates
``dispatch``   the expert dispatch schemes against each other (not in the default run)
=============  =================================================================================================
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from moedrive.bench.cache_suite import cache_suite
from moedrive.bench.closed_loop_suite import closed_loop_suite
from moedrive.bench.dispatch_suite import dispatch_suite
from moedrive.bench.head_suite import head_suite
from moedrive.bench.inference_suite import inference_suite
from moedrive.bench.loader_suite import loader_suite
from moedrive.bench.rows import Log, Row, Settings
from moedrive.bench.startup_suite import startup_suite
from moedrive.bench.tau_sweep_suite import tau_sweep_suite
from moedrive.bench.train_suite import train_suite

SUITES: dict[str, Callable[[Settings, Log], list[Row]]] = {
    "inference": inference_suite,
    "head": head_suite,
    "train": train_suite,
    "loader": loader_suite,
    "tau_sweep": tau_sweep_suite,
    "dispatch": dispatch_suite,
    "startup": startup_suite,
    "cache": cache_suite,
    "closed_loop": closed_loop_suite,
}


DEFAULT_SUITES = ("startup", "inference", "head", "train", "loader", "cache", "tau_sweep", "closed_loop")
"""What ``moedrive bench`` runs unless ``--suites`` says otherwise (``dispatch`` is the scheme comparison)."""


SUITE_BUDGET_S: dict[str, float] = {
    "inference": 200.0,
    "head": 50.0,
    "train": 120.0,
    "loader": 80.0,
    "tau_sweep": 60.0,
    "dispatch": 200.0,
    "startup": 60.0,
    "cache": 150.0,
    "closed_loop": 60.0,
}
"""Seconds after which a suite does only its minimum rounds (keeps the default run under 10 minutes on a loaded
2-core machine; suites usually finish well before)."""


@dataclass(frozen=True)
class Target:
    suite: str
    setup: str | None
    batch: int | None
    case: str
    op: str  # "<=" or ">="
    bound: float
    title: str
    metric: str = "ratio"
    """The row field compared with ``bound``: ``ratio``, or ``value`` for an absolute figure (MB, a count)."""

    def find(self, rows: list[Row]) -> Row | None:
        for row in rows:
            if row.suite != self.suite or row.case != self.case:
                continue
            if self.setup is not None and row.setup.split()[0] != self.setup:
                continue
            if self.batch is not None and row.batch != self.batch:
                continue
            return row
        return None

    def holds(self, ratio: float) -> bool:
        return ratio <= self.bound if self.op == "<=" else ratio >= self.bound


TARGETS: dict[str, Target] = {
    "geminus_vs_single_latency_b1": Target(
        "inference",
        "paper",
        1,
        "geminus",
        "<=",
        1.05,
        "GEMINUS / SingleExpert latency, batch 1, paper config",
    ),
    "geminus_vs_single_latency_b1_small": Target(
        "inference", "embedded", 1, "geminus", "<=", 1.15, "GEMINUS / SingleExpert latency, batch 1, embedded"
    ),
    "head_vs_gru_latency_b1": Target(
        "head",
        None,
        1,
        "geminus",
        "<=",
        1.5,
        "GEMINUS head (router + chosen expert) / one GRU decoder, batch 1",
    ),
    "geminus_vs_single_train_throughput": Target(
        "train", None, None, "geminus", ">=", 0.85, "GEMINUS / SingleExpert training samples/s, embedded"
    ),
    "loader_vs_decode_bound": Target(
        "loader", None, None, "loader", ">=", 0.85, "Bench2Drive loader / JPEG decode+resize bound, samples/s"
    ),
    "tau_sweep_vs_one_pass": Target(
        "tau_sweep",
        None,
        None,
        "sweep_11",
        "<=",
        1.3,
        "tau sweep (1 pass + 11 thresholds) / one evaluation pass",
    ),
    "startup_peak_rss_mb": Target(
        "startup",
        None,
        None,
        "max",
        "<=",
        150.0,
        "largest peak RSS (MB) of --help, data index, b2d-score",
        "value",
    ),
    "startup_torch_imported": Target(
        "startup",
        None,
        None,
        "torch imported",
        "<=",
        0.0,
        "of those 3 commands, how many import torch",
        "value",
    ),
    "cache_bytes_vs_jpeg_bytes": Target(
        "cache", None, None, "bytes", "<=", 1.0, "frame cache bytes / source JPEG bytes, per sample"
    ),
    "cache_loader_vs_decode_bound": Target(
        "cache",
        None,
        None,
        "loader",
        ">=",
        0.85,
        "loader from the cache / its format's decode bound, samples/s",
    ),
    "cache_worker_rss_mb": Target(
        "cache",
        None,
        None,
        "worker_rss",
        "<=",
        500.0,
        "peak RSS (MB) of one loader worker's job, 256x900",
        "value",
    ),
    "simulator_vs_planner_per_frame": Target(
        "closed_loop",
        None,
        1,
        "simulator",
        "<=",
        1.0,
        "embedded simulator (render + physics) / GEMINUS planner forward, ms per closed-loop frame",
    ),
}


GPU_TARGETS: dict[str, Target] = {
    "gpu_train_images_per_s": Target(
        "gpu-loader", None, None, "", ">=", 2500.0, "paper-config training images/s, loader included", "value"
    ),
    "gpu_geminus_vs_single_latency_b1": Target(
        "gpu-latency", None, None, "geminus", "<=", 1.05, "GEMINUS / SingleExpert, batch 1"
    ),
    "gpu_head_vs_gru_latency_b1": Target(
        "gpu-head", None, None, "geminus", "<=", 1.5, "head / one GRU decoder, batch 1"
    ),
    "gpu_geminus_vs_single_train_throughput": Target(
        "gpu-train", None, None, "geminus", ">=", 0.85, "GEMINUS / Single, train"
    ),
    "gpu_loader_vs_decode_bound": Target(
        "gpu-loader", None, None, "loader", ">=", 0.85, "loader+step / loader+decode alone"
    ),
}
"""``moedrive bench --device cuda``'s targets (moedrive.bench.gpu); ``gpu_train_images_per_s`` is the faster of
the two end-to-end loaders, which the run reports itself (no row is "the" figure)."""


def evaluate_targets(
    rows: list[Row],
    targets: dict[str, Target] = TARGETS,
    measured: dict[str, float | None] | None = None,
) -> dict[str, dict[str, Any]]:
    """Each target's figure (from its row, or from ``measured`` by key), its bound and whether it holds."""
    results = {}
    for key, target in targets.items():
        if measured is not None and key in measured:
            ratio = measured[key]
        else:
            row = target.find(rows)
            ratio = None if row is None else float(getattr(row, target.metric))
        results[key] = {
            "ratio": ratio,
            "target": f"{target.op} {target.bound}",
            "pass": None if ratio is None else target.holds(ratio),
            "title": target.title,
        }
    return results

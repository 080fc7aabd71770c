"""Hydra callbacks: after a multirun, gather the jobs of *that* sweep into one ablation table.

Each job writes its ``metrics.json`` with the sweep's id (``sweep_id``, set by ``moedrive`` for every
multirun) and its own overrides; the table keeps exactly the rows of the sweep that just ran, whatever else
the sweep folder holds, with the swept keys as columns. When ``seed`` is swept, each group of jobs that differ
only in their seed also gets its mean and sample standard deviation.
"""

from __future__ import annotations

import json
import math
import os
import statistics
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig

from moedrive.cli.run_config import SWEEP_ID_ENV, swept_keys
from moedrive.runs import atomic_write_text, write_json
from moedrive.types import HORIZONS

FIGURES = ("l2_avg", *(f"l2_{h}" for h in HORIZONS), "router_accuracy", "global_share")


def _pct(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.1f}"


def _figures(run: dict[str, Any]) -> dict[str, float | None]:
    util = run.get("expert_utilization") or {}
    out: dict[str, float | None] = {"l2_avg": run.get("l2_avg")}
    out.update({f"l2_{h}": (run.get("l2") or {}).get(h) for h in HORIZONS})
    out["router_accuracy"] = run.get("router_accuracy")
    out["global_share"] = util.get("global")
    return out


def collect_runs(sweep_dir: Path, sweep_id: str | None) -> list[dict[str, Any]]:
    """The jobs of sweep ``sweep_id`` under ``sweep_dir`` (all jobs with figures when the id is unknown)."""
    runs = []
    for path in sorted(sweep_dir.glob("*/metrics.json")):
        data = json.loads(path.read_text())
        if "l2" in data and (sweep_id is None or data.get("sweep_id") == sweep_id):
            runs.append({**data, "_dir": path.parent.name})
    return runs


def seed_groups(runs: list[dict[str, Any]], keys: list[str]) -> list[dict[str, Any]]:
    """Mean and sample standard deviation of each figure over jobs that differ only in ``seed``."""
    others = [k for k in keys if k != "seed"]
    groups: dict[tuple[str, ...], list[dict[str, Any]]] = {}
    for run in runs:
        overrides = run.get("overrides") or {}
        groups.setdefault(tuple(str(overrides.get(k)) for k in others), []).append(run)
    out = []
    for values, members in groups.items():
        stats: dict[str, Any] = {"keys": dict(zip(others, values)), "n": len(members)}
        for figure in FIGURES:
            xs = [f for f in (_figures(m)[figure] for m in members) if f is not None and math.isfinite(f)]
            stats[figure] = {
                "mean": statistics.fmean(xs) if xs else None,
                "std": statistics.stdev(xs) if len(xs) > 1 else None,
                "n": len(xs),
            }
        out.append(stats)
    return out


def ablation_table(runs: list[dict[str, Any]], keys: list[str] | None = None) -> str:
    """Markdown table of open-loop figures, one row per job, the swept keys as columns."""
    keys = keys or []
    head = ["Run", *keys] + [f"L2 {h}s" for h in HORIZONS] + ["Avg L2", "Router acc %", "Global %", "Samples"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for run in runs:
        util = run.get("expert_utilization") or {}
        overrides = run.get("overrides") or {}
        cells = [str(run.get("_dir", run.get("experiment")))]
        cells += [str(overrides.get(k, "-")) for k in keys]
        cells += [f"{run['l2'][h]:.3f}" for h in HORIZONS] + [f"{run['l2_avg']:.3f}"]
        cells += [_pct(run.get("router_accuracy")), _pct(util.get("global")), str(run.get("num_samples"))]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def seed_table(groups: list[dict[str, Any]]) -> str:
    if not groups:
        return ""
    keys = list(groups[0]["keys"])
    head = [*keys, "Seeds", "Avg L2 mean", "Avg L2 std", "Router acc % mean", "Router acc % std"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]

    def num(value: float | None, scale: float = 1.0) -> str:
        return "-" if value is None else f"{scale * value:.3f}"

    for group in groups:
        cells = [group["keys"][k] for k in keys] + [str(group["n"])]
        cells += [num(group["l2_avg"]["mean"]), num(group["l2_avg"]["std"])]
        cells += [num(group["router_accuracy"]["mean"], 100), num(group["router_accuracy"]["std"], 100)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


class AblationTable(Callback):
    """Writes ``ablation.md`` / ``ablation.json`` in the sweep folder and prints the table."""

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        sweep_dir = Path(str(config.hydra.sweep.dir))
        keys = swept_keys(list(config.hydra.overrides.task))
        sweep_id = os.environ.get(SWEEP_ID_ENV)
        runs = collect_runs(sweep_dir, sweep_id)
        if not runs:
            return
        table = ablation_table(runs, keys)
        groups = seed_groups(runs, keys) if "seed" in keys else []
        text = f"# Ablation ({config.command}, {len(runs)} runs)\n\n{table}\n"
        if groups:
            text += f"\n## Mean and standard deviation over seeds\n\n{seed_table(groups)}\n"
        atomic_write_text(sweep_dir / "ablation.md", text)
        report = {"sweep_id": sweep_id, "swept_keys": keys, "runs": runs, "seed_groups": groups}
        write_json(sweep_dir / "ablation.json", report)  # atomic, strict (null for a non-finite figure)
        print(f"\n{text}\n[moedrive] ablation table: {sweep_dir / 'ablation.md'}")

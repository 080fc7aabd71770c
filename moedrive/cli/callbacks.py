"""Hydra callbacks: after a multirun, gather every job's metrics.json into one ablation table."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig

from moedrive.types import HORIZONS


def _pct(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.1f}"


def ablation_table(runs: list[dict[str, Any]]) -> str:
    """Markdown table of open-loop figures, one row per run (Table III's rows, open-loop columns)."""
    head = ["Run"] + [f"L2 {h}s" for h in HORIZONS] + ["Avg L2", "Router acc %", "Global %", "Samples"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for run in runs:
        util = run.get("expert_utilization") or {}
        cells = [str(run.get("experiment", run.get("_dir")))]
        cells += [f"{run['l2'][h]:.3f}" for h in HORIZONS] + [f"{run['l2_avg']:.3f}"]
        cells += [_pct(run.get("router_accuracy")), _pct(util.get("global")), str(run.get("num_samples"))]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def collect_runs(sweep_dir: Path) -> list[dict[str, Any]]:
    runs = []
    for path in sorted(sweep_dir.glob("*/metrics.json")):
        data = json.loads(path.read_text())
        if "l2" in data:
            runs.append({**data, "_dir": path.parent.name})
    return runs


class AblationTable(Callback):
    """Writes ``ablation.md`` / ``ablation.json`` in the sweep folder and prints the table."""

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        sweep_dir = Path(str(config.hydra.sweep.dir))
        runs = collect_runs(sweep_dir)
        if not runs:
            return
        table = ablation_table(runs)
        (sweep_dir / "ablation.md").write_text(
            f"# Ablation ({config.command}, {len(runs)} runs)\n\n{table}\n"
        )
        (sweep_dir / "ablation.json").write_text(json.dumps(runs, indent=2) + "\n")
        print(f"\n{table}\n\n[moedrive] ablation table: {sweep_dir / 'ablation.md'}")

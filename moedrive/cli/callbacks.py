"""Hydra callbacks: after a multirun, gather the jobs of *that* sweep into one ablation table.

Each job writes its ``metrics.json`` with the sweep's id (``sweep_id``, set by ``moedrive`` for every
multirun) and its own overrides; the table keeps exactly the rows of the sweep that just ran, whatever else
the sweep folder holds, with the swept keys as columns. When ``seed`` is swept, each group of jobs that differ
only in their seed also gets its mean and sample standard deviation.

A job that fails (an exception, a config refused by its checks) writes ``failed.json`` instead
(:func:`record_failed_job`): it is one row marked ``failed`` with its error line, every other job keeps its row,
and the multirun exits non-zero (:func:`sweep_failures`). A fit returns its monitored validation metric
(:func:`objective`, ``checkpoint.monitor``), the value Hydra's optimising sweepers (Optuna, Nevergrad, Ax)
minimise; a failed job returns NaN, which Optuna records as a failed trial.
"""

from __future__ import annotations

import json
import math
import os
import statistics
import sys
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig

from moedrive.cli.run_config import SWEEP_ID_ENV, swept_keys
from moedrive.errors import UserError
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


FAILED_FILE = "failed.json"
#: the jobs of the last multirun that failed (set by AblationTable in the launching process)
_last_failures: list[dict[str, Any]] = []


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if isinstance(exc, UserError) else f"{type(exc).__name__}: {text}"


def record_failed_job(run_dir: Path, experiment: str, exc: BaseException) -> dict[str, Any]:
    """Write ``<run_dir>/failed.json`` for a multirun job that failed: its sweep id, overrides and error line."""
    from moedrive.cli.run_config import job_identity

    record = {"status": "failed", "error": _one_line(exc), "experiment": experiment, "run_dir": str(run_dir)}
    record.update(job_identity())
    run_dir.mkdir(parents=True, exist_ok=True)
    write_json(run_dir / FAILED_FILE, record)
    return record


def objective(metrics: dict[str, Any] | None, monitor: str) -> float | None:
    """The fit's monitored validation figure (``checkpoint.monitor``, e.g. ``val/l2_avg`` -> ``l2_avg``)."""
    if not metrics:
        return None
    key = monitor.split("/", 1)[1] if monitor.startswith(("val/", "test/")) else monitor
    value = metrics.get(key)
    return float(value) if isinstance(value, (int, float)) else None


def collect_runs(sweep_dir: Path, sweep_id: str | None) -> list[dict[str, Any]]:
    """The jobs of sweep ``sweep_id`` under ``sweep_dir`` (all jobs with figures when the id is unknown).

    A job of this sweep with a ``failed.json`` is a failed row (``status: failed``, ``error``), even when a
    ``metrics.json`` of the same sweep exists (it failed after measuring).
    """
    runs = []
    for folder in sorted(p for p in sweep_dir.iterdir() if p.is_dir()) if sweep_dir.is_dir() else []:
        failed = folder / FAILED_FILE
        if failed.is_file() and sweep_id is not None:
            data = json.loads(failed.read_text())
            if data.get("sweep_id") == sweep_id:
                runs.append({**data, "_dir": folder.name})
                continue
        path = folder / "metrics.json"
        if not path.is_file():
            continue
        data = json.loads(path.read_text())
        if "l2" in data and (sweep_id is None or data.get("sweep_id") == sweep_id):
            runs.append({**data, "_dir": folder.name})
    return runs


def is_failed(run: dict[str, Any]) -> bool:
    return run.get("status") == "failed"


def sweep_failures() -> list[dict[str, Any]]:
    """The failed jobs of the multirun that just ended in this process (empty when none, or none ran)."""
    return list(_last_failures)


def seed_groups(runs: list[dict[str, Any]], keys: list[str]) -> list[dict[str, Any]]:
    """Mean and sample standard deviation of each figure over jobs that differ only in ``seed``."""
    others = [k for k in keys if k != "seed"]
    groups: dict[tuple[str, ...], list[dict[str, Any]]] = {}
    for run in (r for r in runs if not is_failed(r)):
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
    """Markdown table of open-loop figures, one row per job, the swept keys as columns.

    When a job failed, a last column ``Status`` says ``ok`` or ``failed: <its error line>``.
    """
    keys = keys or []
    any_failed = any(is_failed(r) for r in runs)
    head = ["Run", *keys] + [f"L2 {h}s" for h in HORIZONS] + ["Avg L2", "Router acc %", "Global %", "Samples"]
    head += ["Status"] if any_failed else []
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for run in runs:
        util = run.get("expert_utilization") or {}
        overrides = run.get("overrides") or {}
        cells = [str(run.get("_dir", run.get("experiment")))]
        cells += [str(overrides.get(k, "-")) for k in keys]
        if is_failed(run):
            cells += ["-"] * (len(HORIZONS) + 4)
            cells.append("failed: " + str(run.get("error", "")).replace("|", "\\|"))
        else:
            cells += [f"{run['l2'][h]:.3f}" for h in HORIZONS] + [f"{run['l2_avg']:.3f}"]
            cells += [_pct(run.get("router_accuracy")), _pct(util.get("global")), str(run.get("num_samples"))]
            cells += ["ok"] if any_failed else []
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

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        _last_failures.clear()

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        sweep_dir = Path(str(config.hydra.sweep.dir))
        keys = swept_keys(list(config.hydra.overrides.task))
        params = (config.hydra.get("sweeper") or {}).get(
            "params"
        ) or {}  # an optimising sweeper's search space
        keys += [str(k) for k in params if str(k) not in keys]
        sweep_id = os.environ.get(SWEEP_ID_ENV)
        runs = collect_runs(sweep_dir, sweep_id)
        _last_failures[:] = [r for r in runs if is_failed(r)]
        if not runs:
            others = collect_runs(sweep_dir, None) if sweep_id is not None else []
            if others:  # jobs measured, none under this sweep's id: never a sweep without its table, silently
                ids = ", ".join(sorted({str(r.get("sweep_id")) for r in others}))
                error = f"no job under {sweep_dir} carries this sweep's id {sweep_id} (found: {ids})"
                _last_failures.append({"_dir": str(sweep_dir), "status": "failed", "error": error})
                print(f"moedrive: error: {error}; no ablation table written", file=sys.stderr)
            return
        table = ablation_table(runs, keys)
        groups = seed_groups(runs, keys) if "seed" in keys else []
        failed = f", {len(_last_failures)} failed" if _last_failures else ""
        text = f"# Ablation ({config.command}, {len(runs)} runs{failed})\n\n{table}\n"
        if groups:
            text += f"\n## Mean and standard deviation over seeds\n\n{seed_table(groups)}\n"
        atomic_write_text(sweep_dir / "ablation.md", text)
        report = {"sweep_id": sweep_id, "swept_keys": keys, "runs": runs, "seed_groups": groups}
        write_json(sweep_dir / "ablation.json", report)  # atomic, strict (null for a non-finite figure)
        print(f"\n{text}\n[moedrive] ablation table: {sweep_dir / 'ablation.md'}")
        for run in _last_failures:
            print(f"moedrive: error: job {run['_dir']} failed: {run.get('error')}", file=sys.stderr)


def sweep_objective(metrics: dict[str, Any] | None, cfg: DictConfig) -> float | None:
    """What a job returns to Hydra's sweeper: the monitored metric (``checkpoint.monitor``) of its metrics."""
    monitor = str((cfg.get("checkpoint") or {}).get("monitor") or "val/l2_avg")
    return objective(metrics, monitor)


def failed_job(cfg: DictConfig, exc: BaseException) -> float:
    """Record a failed multirun job (``failed.json`` in its folder) and return NaN (a failed trial)."""
    from hydra.core.hydra_config import HydraConfig

    run_dir = Path(HydraConfig.get().runtime.output_dir)
    record_failed_job(run_dir, str(cfg.get("experiment_name", "")), exc)
    return math.nan


def finished_fit(run_dir: Path, global_step: int, cfg: DictConfig) -> dict[str, Any] | None:
    """The metrics of a fit that already ended at the checkpoint it would resume from, or None.

    A re-run of a finished fit (the same config, or one changed only in result-neutral keys such as
    ``logger=``) has nothing left to train: instead of resuming into zero steps it says so in one line and
    keeps the finished run's figures. Its ``metrics.json`` gets this job's sweep id and overrides, so the
    ablation table of a re-run sweep still lists it. None (resume as usual) when the folder's metrics are of
    another step or ``trainer.max_epochs`` / ``max_steps`` now allow more training.
    """
    from moedrive.cli.run_config import job_identity

    path = run_dir / "metrics.json"
    if not path.is_file():
        return None
    try:
        metrics = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if metrics.get("command") != "fit" or metrics.get("global_step") != global_step:
        return None
    epochs_done = int(metrics.get("epoch", -1)) + 1
    max_epochs, max_steps = cfg.trainer.get("max_epochs"), cfg.trainer.get("max_steps")
    by_epochs = max_epochs not in (None, -1) and epochs_done >= int(max_epochs)
    by_steps = max_steps not in (None, -1) and global_step >= int(max_steps)
    if not (by_epochs or by_steps):
        return None
    metrics.update(job_identity())
    write_json(path, metrics)
    print(
        f"[moedrive] {run_dir} already finished (epoch {epochs_done}, step {global_step}): nothing to train, "
        f"metrics.json kept (raise trainer.max_epochs to train longer, or resume=false to start again)",
        flush=True,
    )
    return metrics

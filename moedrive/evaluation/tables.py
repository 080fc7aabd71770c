"""Markdown tables of open-loop figures in the paper's layouts (Tables I, IV and V)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from moedrive.scenarios import SUBSET_TITLES, SUBSETS


def _pct(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.2f}%"


def open_loop_table(metrics: dict[str, Any]) -> str:
    """Table I (open loop): L2 at each horizon and their mean."""
    horizons = list(metrics["l2"])
    head = "| " + " | ".join(f"L2 {h} s (m)" for h in horizons) + " | Avg. L2 (m) |"
    sep = "|" + "---|" * (len(horizons) + 1)
    row = "| " + " | ".join(f"{metrics['l2'][h]:.3f}" for h in horizons) + f" | {metrics['l2_avg']:.3f} |"
    return "\n".join([head, sep, row])


def router_accuracy_table(metrics: dict[str, Any]) -> str:
    """Table IV: router accuracy overall and per subset (strict and any-label)."""
    if metrics.get("router_accuracy") is None:
        return "_No scenario router: router accuracy does not apply._"
    head = "| Accuracy | Overall | " + " | ".join(SUBSET_TITLES[s] for s in SUBSETS) + " |"
    sep = "|---|" + "---|" * (len(SUBSETS) + 1)
    rows = []
    for label, overall, per in (
        ("strict", "router_accuracy", "router_accuracy_per_subset"),
        ("any label", "router_accuracy_any", "router_accuracy_any_per_subset"),
    ):
        cells = [_pct(metrics[overall])] + [_pct(metrics[per].get(s)) for s in SUBSETS]
        rows.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join([head, sep, *rows])


def utilization_table(metrics: dict[str, Any]) -> str:
    """Table V: expert utilisation (%) overall and per subset."""
    experts = list(metrics["expert_utilization"])
    head = "| Expert | Overall | " + " | ".join(SUBSET_TITLES[s] for s in SUBSETS) + " |"
    sep = "|---|" + "---|" * (len(SUBSETS) + 1)
    rows = []
    per_subset = metrics.get("expert_utilization_per_subset") or {}
    for expert in experts:
        cells = [_pct(metrics["expert_utilization"][expert])]
        cells += [_pct((per_subset.get(s) or {}).get(expert)) for s in SUBSETS]
        rows.append(f"| {expert} | " + " | ".join(cells) + " |")
    return "\n".join([head, sep, *rows])


def write_tables(metrics: dict[str, Any], path: Path) -> None:
    title = (
        f"{metrics.get('experiment', '')} ({metrics.get('stage', '')}, {metrics.get('num_samples')} samples"
    )
    title += f", tau={metrics['tau']})" if metrics.get("tau") is not None else ")"
    text = [
        f"# Open-loop results: {title}",
        "",
        "## Table I: open-loop L2",
        open_loop_table(metrics),
        "",
        "## Table IV: router accuracy",
        router_accuracy_table(metrics),
        "",
        "## Table V: expert utilisation",
        utilization_table(metrics),
        "",
    ]
    from moedrive.runs import atomic_write_text

    atomic_write_text(Path(path), "\n".join(text), what="tables")

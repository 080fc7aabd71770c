"""Markdown tables in the paper's layouts: Table III (closed loop), Table I (open-loop L2), IV and V.

One function per layout; the demo and the study pass their own cell formats (a plain figure, or a mean with its
95% interval).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from moedrive.subsets import SUBSET_TITLES, SUBSETS
from moedrive.types import HORIZONS

VARIANT_TITLES = {
    "expert": "Rule-based expert (privileged)",
    "zero_policy": "Zero-waypoint policy",
    "single_expert": "SingleExpert-E2E",
    "vanilla_moe": "VanillaMoE-E2E (1)",
    "scenario_moe": "ScenarioMoE-E2E (1+2)",
    "geminus": "GEMINUS (1+2+3)",
}
"""The rows' names in the paper's tables."""

Column = tuple[str, Callable[[Mapping[str, Any]], str]]
"""An extra column: its title and the cell of a row."""


def _pct(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.2f}%"


def table_iii(
    rows: Mapping[str, Mapping[str, Any]],
    cell: Callable[[Any], str],
    ability_cell: Callable[[Any], str],
    lead: Sequence[Column] = (),
    trail: Sequence[Column] = (),
) -> str:
    """The paper's Table III layout: one row per model (``rows``: name -> its figures) with its Driving Score,
    Success Rate and MultiAbility mean (``cell``), each ability's success (``ability_cell``; ``None`` where the
    row has none), and the ``lead`` / ``trail`` columns before and after the scores."""
    head = [
        "Method",
        *(title for title, _ in lead),
        "Driving Score",
        "Success Rate (%)",
        "MultiAbility Mean (%)",
    ]
    head += [SUBSET_TITLES[s] for s in SUBSETS] + [title for title, _ in trail]
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    for name, row in rows.items():
        abilities = row.get("abilities") or {}
        cells = [VARIANT_TITLES.get(name, name), *(column(row) for _, column in lead)]
        cells += [cell(row["driving_score"]), cell(row["success_rate"]), cell(row["multi_ability_mean"])]
        cells += [ability_cell(abilities.get(s)) for s in SUBSETS]
        cells += [column(row) for _, column in trail]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def open_loop_table(
    rows: Mapping[str, Mapping[str, Any]], l2_cell: Callable[[Any], str], accuracy_cell: Callable[[Any], str]
) -> str:
    """Open loop per model (``rows``: name -> its figures): the mean L2, the L2 at each horizon (``l2_cell``;
    ``None`` where the row has no such horizon) and the router accuracy (``accuracy_cell``)."""
    lines = [
        "| Method | Avg. L2 (m) | " + " | ".join(f"L2 {h} s" for h in HORIZONS) + " | Router accuracy (%) |",
        "|---|" + "---:|" * (len(HORIZONS) + 2),
    ]
    for name, m in rows.items():
        l2 = m.get("l2") or {}
        cells = [
            l2_cell(m["l2_avg"]),
            *(l2_cell(l2.get(h)) for h in HORIZONS),
            accuracy_cell(m.get("router_accuracy")),
        ]
        lines.append(f"| {VARIANT_TITLES.get(name, name)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def l2_table(metrics: dict[str, Any]) -> str:
    """Table I of one run (open loop): L2 at each horizon and their mean."""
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
        l2_table(metrics),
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

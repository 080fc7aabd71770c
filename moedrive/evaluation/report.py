"""The demo report: the paper's Table III / IV / V layouts and figures, from runs the demo made.

Everything here formats or draws numbers it is given (closed-loop b2d scores, open-loop metrics.json, per-step
expert logs); nothing is computed twice or filled in by hand.
"""

from __future__ import annotations

import io
import json
from collections import Counter
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from moedrive.evaluation.figures import save_figure
from moedrive.evaluation.tables import router_accuracy_table, utilization_table
from moedrive.runs import atomic_write_bytes, atomic_write_text
from moedrive.scenarios import EMBEDDED_SCENARIO_TYPE_SUBSETS, EXPERT_COLOURS, SUBSET_TITLES, SUBSETS

_FALLBACK = [(230, 159, 0), (86, 180, 233), (0, 158, 115), (240, 228, 66), (0, 114, 178), (213, 94, 0)]

VARIANT_TITLES = {
    "expert": "Rule-based expert (privileged)",
    "zero_policy": "Zero-waypoint policy",
    "single_expert": "SingleExpert-E2E",
    "vanilla_moe": "VanillaMoE-E2E (1)",
    "scenario_moe": "ScenarioMoE-E2E (1+2)",
    "geminus": "GEMINUS (1+2+3)",
}


def expert_colour(name: str, index: int = 0) -> tuple[int, int, int]:
    return EXPERT_COLOURS.get(name, _FALLBACK[index % len(_FALLBACK)])


def ability_of(scenario_name: str) -> list[str]:
    return [SUBSETS[i] for i in EMBEDDED_SCENARIO_TYPE_SUBSETS.get(scenario_name, ())]


def closed_loop_utilization(records: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, float]]:
    """Per ability: fraction of policy steps each expert drove (from the routes' per-step expert logs)."""
    per_ability: dict[str, Counter] = {subset: Counter() for subset in SUBSETS}
    overall: Counter = Counter()
    for record in records:
        log = record.get("meta", {}).get("expert_log", [])
        overall.update(log)
        for subset in ability_of(record["scenario_name"]):
            per_ability[subset].update(log)
    result = {}
    for name, counts in [("overall", overall), *per_ability.items()]:
        total = sum(counts.values())
        result[name] = {k: v / total for k, v in sorted(counts.items())} if total else {}
    return result


# -- figures ----------------------------------------------------------------------------------------------------


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_ds_vs_tau(points: Sequence[tuple[float, float, float]], path: Path) -> None:
    """Closed-loop Driving Score and Success Rate of GEMINUS against the threshold tau (the paper's Fig. 5)."""
    plt = _pyplot()
    taus, ds, sr = zip(*sorted(points))
    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=120)
    ax.plot(taus, ds, "o-", label="Driving Score")
    ax.plot(taus, sr, "s--", label="Success Rate (%)")
    ax.set_xlabel("uncertainty threshold tau")
    ax.set_ylabel("score")
    ax.set_title("GEMINUS closed loop vs tau (embedded simulator)")
    ax.set_ylim(0, 105)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def plot_utilization_per_ability(
    utilization: Mapping[str, Mapping[str, float]], experts: list[str], path: Path
) -> None:
    """Stacked bars: share of closed-loop steps each expert drove, per ability (Table V, closed loop)."""
    plt = _pyplot()
    groups = ["overall", *SUBSETS]
    fig, ax = plt.subplots(figsize=(8, 3.4), dpi=120)
    bottom = np.zeros(len(groups))
    for i, expert in enumerate(experts):
        values = np.array([utilization.get(g, {}).get(expert, 0.0) * 100 for g in groups])
        colour = np.array(expert_colour(expert, i)) / 255
        ax.bar(range(len(groups)), values, bottom=bottom, color=colour, edgecolor="white", label=expert)
        bottom += values
    ax.set_xticks(range(len(groups)), ["Overall"] + [SUBSET_TITLES[s] for s in SUBSETS], rotation=15)
    ax.set_ylabel("% of policy steps")
    ax.set_title("GEMINUS expert utilisation per ability (closed loop)")
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def draw_trajectories(
    image: np.ndarray,
    trajectories: Mapping[str, np.ndarray],
    chosen: str,
    meters_per_pixel: float,
    ego_pixel: tuple[float, float],
    scale: int = 3,
    title: str = "",
):
    """Every expert's predicted waypoints on the ego-aligned camera frame, the chosen one thick and outlined.

    The camera maps ego (forward, right) to (column, row) = ego_pixel + (forward, right) / meters_per_pixel.
    """
    from PIL import Image, ImageDraw

    canvas = Image.fromarray(image).resize((image.shape[1] * scale, image.shape[0] * scale), Image.NEAREST)
    draw = ImageDraw.Draw(canvas)
    names = list(trajectories)
    ordered = [n for n in names if n != chosen] + [chosen]
    for name in ordered:
        points = np.vstack([[0.0, 0.0], np.asarray(trajectories[name])])
        pixels = [
            ((ego_pixel[0] + f / meters_per_pixel) * scale, (ego_pixel[1] + r / meters_per_pixel) * scale)
            for f, r in points
        ]
        colour = expert_colour(name, names.index(name))
        if name == chosen:
            draw.line(pixels, fill=(255, 255, 255), width=7)
        draw.line(pixels, fill=colour, width=4 if name == chosen else 2)
        for x, y in pixels[1:]:
            draw.ellipse([x - 2, y - 2, x + 2, y + 2], fill=colour)
    draw.rectangle([0, 0, canvas.width, 13], fill=(0, 0, 0))
    draw.text((3, 1), f"{title}  driving: {chosen}", fill=(255, 255, 255))
    return canvas


def qualitative_grid(panels: Sequence[Any], experts: list[str], path: Path) -> None:
    """One panel per ability plus a colour legend (the paper's Fig. 6)."""
    from PIL import Image, ImageDraw

    if not panels:
        return
    width, height = panels[0].size
    legend_h = 18
    grid = Image.new(
        "RGB", (width * 2 + 6, (height + 6) * ((len(panels) + 1) // 2) + legend_h), (255, 255, 255)
    )
    for i, panel in enumerate(panels):
        grid.paste(panel, ((i % 2) * (width + 6), (i // 2) * (height + 6) + legend_h))
    draw = ImageDraw.Draw(grid)
    x = 4
    for i, name in enumerate(experts):
        draw.rectangle([x, 4, x + 10, 14], fill=expert_colour(name, i))
        draw.text((x + 14, 3), name, fill=(0, 0, 0))
        x += 16 + 7 * len(name)
    buffer = io.BytesIO()
    grid.save(buffer, format=Path(path).suffix.lstrip(".").upper() or "PNG")
    atomic_write_bytes(path, buffer.getvalue(), what="figure")


# -- markdown / json -------------------------------------------------------------------------------------------


def _fmt(value: float | None, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def table_iii(closed_loop: Mapping[str, Mapping[str, Any]]) -> str:
    """The paper's Table III layout (DS, SR, MultiAbility mean) plus the route count and ability columns."""
    head = "| Method | Driving Score | Success Rate (%) | MultiAbility Mean (%) | " + " | ".join(
        SUBSET_TITLES[s] for s in SUBSETS
    )
    lines = [head + " | Routes |", "|---|---:|---:|---:|" + "---:|" * len(SUBSETS) + "---:|"]
    for variant, row in closed_loop.items():
        abilities = row.get("abilities") or {}
        cells = [
            VARIANT_TITLES.get(variant, variant),
            _fmt(row["driving_score"]),
            _fmt(row["success_rate"]),
            _fmt(row["multi_ability_mean"]),
            *(_fmt(abilities.get(s)) for s in SUBSETS),
            str(row["routes"]),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def open_loop_table(open_loop: Mapping[str, Mapping[str, Any]]) -> str:
    lines = [
        "| Method | Avg. L2 (m) | L2 0.5 s | L2 1.0 s | L2 1.5 s | L2 2.0 s | Router accuracy (%) |",
        "|---|" + "---:|" * 6,
    ]
    for variant, m in open_loop.items():
        acc = m.get("router_accuracy")
        l2 = m.get("l2", {})
        lines.append(
            f"| {VARIANT_TITLES.get(variant, variant)} | {m['l2_avg']:.3f} | "
            + " | ".join(f"{l2.get(h, float('nan')):.3f}" for h in ("0.5", "1.0", "1.5", "2.0"))
            + f" | {'-' if acc is None else f'{100 * acc:.2f}'} |"
        )
    return "\n".join(lines)


def write_report(out_dir: Path, report: Mapping[str, Any], geminus_metrics: Mapping[str, Any] | None) -> Path:
    """``report.md`` + ``report.json`` in ``out_dir`` from the collected figures."""
    out_dir = Path(out_dir)
    atomic_write_text(out_dir / "report.json", json.dumps(report, indent=2) + "\n", what="report")
    meta = report["meta"]
    lines = [
        "# moedrive demo: GEMINUS and its ablations in the embedded simulator",
        "",
        f"Generated by `make demo` (`moedrive demo`) on {meta['machine']}, seed {meta['seed']}, in "
        f"{meta['wall_minutes']:.1f} minutes. Every figure below comes from runs this demo made: "
        f"{meta['train_clips']} training and {meta['val_clips']} validation clips recorded by the rule-based "
        f"expert, {meta['epochs']} training epochs per variant, {meta['eval_routes']} held-out closed-loop routes "
        f"({meta['eval_routes_per_type']} per scenario type, seeds disjoint from the recorded ones).",
        "",
        "## Closed loop (the paper's Table III layout)",
        "",
        table_iii(report["closed_loop"]),
        "",
        "Driving Score = mean over routes of route completion x infraction penalties (Bench2Drive semantics);",
        "Success Rate = routes completed without infractions; abilities = success rate per GEMINUS subset; scored",
        "with `moedrive b2d-score --abilities embedded` on the leaderboard-format results in `closed_loop/`.",
        "",
        "![DS vs tau](ds_vs_tau.png)",
        "",
        "## Open loop (validation clips)",
        "",
        open_loop_table(report["open_loop"]),
        "",
    ]
    if geminus_metrics is not None:
        lines += [
            "### Table IV: GEMINUS router accuracy",
            "",
            router_accuracy_table(dict(geminus_metrics)),
            "",
            "### Table V: GEMINUS expert utilisation (open loop, %)",
            "",
            utilization_table(dict(geminus_metrics)),
            "",
        ]
    lines += [
        "## Expert utilisation per ability (closed loop)",
        "",
        "![utilisation](utilization_per_ability.png)",
        "",
        "## Qualitative: every expert's trajectory, the driving one outlined (Fig. 6)",
        "",
        "![qualitative](qualitative.png)",
        "",
        f"A closed-loop route with the active expert named: ![route]({meta.get('gif', 'route.gif')})",
        "",
        "## Timing",
        "",
        "| step | seconds |",
        "|---|---:|",
        *[f"| {step} | {seconds:.1f} |" for step, seconds in meta["timings"].items()],
        "",
    ]
    path = out_dir / "report.md"
    atomic_write_text(path, "\n".join(lines), what="report")
    return path

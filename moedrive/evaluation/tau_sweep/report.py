"""The tau sweep's outputs: the Markdown table, the two figures against tau, and the files ``moedrive tau-sweep``
writes (:func:`write_sweep`)."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from moedrive.evaluation.figures import save_figure
from moedrive.evaluation.tau_sweep.routing import tau_key
from moedrive.subsets import EXPERT_COLOURS as SCENE_EXPERT_COLOURS
from moedrive.subsets import SUBSET_TITLES

GLOBAL_COLOUR = "#7f7f7f"
EXPERT_COLOURS = {  # hex of the paper's Fig. 6 scene-expert colours (moedrive.subsets.EXPERT_COLOURS)
    name: "#{:02x}{:02x}{:02x}".format(*rgb) for name, rgb in SCENE_EXPERT_COLOURS.items() if name != "global"
}


def _ordered(results: Mapping[str, Mapping[str, Any]]) -> list[tuple[float, Mapping[str, Any]]]:
    return sorted(((float(m.get("tau", k)), m) for k, m in results.items()), key=lambda x: x[0])


def _expert_names(results: Mapping[str, Mapping[str, Any]]) -> list[str]:
    first = next(iter(results.values()))
    return list(first["expert_utilization"])  # the router's order: the Global Expert first


def _title(name: str) -> str:
    return SUBSET_TITLES.get(name, name)


def _num(value: float | None) -> float:
    return float("nan") if value is None else float(value)


def markdown_table(results: Mapping[str, Mapping[str, Any]], title: str | None = None) -> str:
    """tau | Avg. L2 | router accuracy (strict, any label) | Global Expert % | each scene expert %."""
    names = _expert_names(results)
    global_name, scenes = names[0], names[1:]

    def pct(value: float | None) -> str:
        return "-" if value is None else f"{100 * value:.2f}"

    head = (
        "| tau | Avg. L2 (m) | Router acc. (%) | Router acc. any (%) | Global Expert (%) | "
        + " | ".join(f"{_title(n)} (%)" for n in scenes)
        + " |"
    )
    sep = "|" + "---|" * (5 + len(scenes))
    ordered = _ordered(results)
    best = min(ordered, key=lambda x: x[1]["l2_avg"])[0]
    rows = []
    for tau, m in ordered:
        util = m["expert_utilization"]
        l2 = f"{m['l2_avg']:.4f}"
        if tau == best:
            l2 = f"**{l2}**"
        cells = [tau_key(tau), l2, pct(m.get("router_accuracy")), pct(m.get("router_accuracy_any"))]
        cells += [pct(util.get(global_name))] + [pct(util.get(n)) for n in scenes]
        rows.append("| " + " | ".join(cells) + " |")
    lines = [f"# {title}", ""] if title else []
    lines += [head, sep, *rows, ""]
    lines.append(
        f"Lowest Avg. L2 at tau = {best:g} (bold). U(x) >= tau routes to the Global Expert, so tau = 0 is the "
        "Global Expert alone; router accuracy (argmax scene prediction) does not depend on tau. "
        f"{next(iter(results.values()))['num_samples']} samples."
    )
    return "\n".join(lines) + "\n"


def plot_metrics_vs_tau(results: Mapping[str, Mapping[str, Any]], path: str | Path) -> Path:
    """PNG: Avg. L2 (and per horizon) vs tau; Global Expert utilisation and router accuracy vs tau."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ordered = _ordered(results)
    taus = [t for t, _ in ordered]
    global_name = _expert_names(results)[0]
    fig, (ax_l2, ax_route) = plt.subplots(1, 2, figsize=(11, 4.2))

    ax_l2.plot(taus, [m["l2_avg"] for _, m in ordered], "o-", color="black", lw=2, label="Avg. L2")
    horizons = list(ordered[0][1]["l2"])
    for h in horizons:
        ax_l2.plot(taus, [m["l2"][h] for _, m in ordered], ".--", lw=1, alpha=0.7, label=f"L2 @ {h} s")
    best_tau, best = min(ordered, key=lambda x: x[1]["l2_avg"])
    ax_l2.axvline(best_tau, color="tab:red", ls=":", lw=1, label=f"best tau = {best_tau:g}")
    ax_l2.set_xlabel("uncertainty threshold tau")
    ax_l2.set_ylabel("L2 error (m)")
    ax_l2.set_title("Open-loop L2 vs tau")
    ax_l2.legend(fontsize=8)
    ax_l2.grid(alpha=0.3)

    ax_route.plot(
        taus,
        [_num(m["expert_utilization"][global_name]) for _, m in ordered],
        "o-",
        color=GLOBAL_COLOUR,
        lw=2,
        label="Global Expert utilisation",
    )
    if ordered[0][1].get("router_accuracy") is not None:
        ax_route.plot(
            taus,
            [_num(m["router_accuracy"]) for _, m in ordered],
            "--",
            label="router accuracy, strict (tau-independent)",
        )
        ax_route.plot(
            taus,
            [_num(m["router_accuracy_any"]) for _, m in ordered],
            ":",
            label="router accuracy, any label (tau-independent)",
        )
    ax_route.set_ylim(-0.03, 1.03)
    ax_route.set_xlabel("uncertainty threshold tau")
    ax_route.set_ylabel("fraction of samples")
    ax_route.set_title("Global Expert share vs tau")
    ax_route.legend(fontsize=8)
    ax_route.grid(alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    save_figure(fig, path, dpi=120)
    plt.close(fig)
    return path


def plot_utilization_vs_tau(results: Mapping[str, Mapping[str, Any]], path: str | Path) -> Path:
    """PNG: stacked utilisation of each expert (overall) vs tau."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ordered = _ordered(results)
    taus = [t for t, _ in ordered]
    names = _expert_names(results)
    step = min((b - a for a, b in zip(taus, taus[1:])), default=0.1) or 0.1
    fig, ax = plt.subplots(figsize=(8, 4.5))
    bottom = [0.0] * len(taus)
    cycle = iter(plt.rcParams["axes.prop_cycle"].by_key()["color"])
    for i, name in enumerate(names):
        shares = [_num(m["expert_utilization"][name]) for _, m in ordered]
        shares = [0.0 if s != s else s for s in shares]
        colour = GLOBAL_COLOUR if i == 0 else EXPERT_COLOURS.get(name) or next(cycle)
        label = (
            ("Global Expert" if name == "global" else f"{name} (Global Expert)") if i == 0 else _title(name)
        )
        ax.bar(taus, shares, width=0.8 * step, bottom=bottom, color=colour, label=label, edgecolor="white")
        bottom = [b + s for b, s in zip(bottom, shares)]
    ax.set_xticks(taus)
    ax.set_xticklabels([tau_key(t) for t in taus])
    ax.set_ylim(0, 1)
    ax.set_xlabel("uncertainty threshold tau")
    ax.set_ylabel("expert utilisation (fraction of samples)")
    ax.set_title("Expert utilisation vs tau")
    ax.legend(fontsize=8, loc="center left", bbox_to_anchor=(1.0, 0.5))
    fig.tight_layout()
    path = Path(path)
    save_figure(fig, path, dpi=120)
    plt.close(fig)
    return path


def write_sweep(
    results: Mapping[str, Mapping[str, Any]], out_dir: str | Path, title: str | None = None
) -> dict[str, Path]:
    """Write ``tau_sweep.json``, ``tau_sweep.md``, ``metrics_vs_tau.png`` and ``utilization_vs_tau.png``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        "json": out / "tau_sweep.json",
        "markdown": out / "tau_sweep.md",
        "metrics_plot": out / "metrics_vs_tau.png",
        "utilization_plot": out / "utilization_vs_tau.png",
    }
    from moedrive.runs import atomic_write_text

    # each file atomically (moedrive.runs): a full disk keeps the previous one and raises FileWriteError
    atomic_write_text(paths["json"], json.dumps(dict(results), indent=2) + "\n", what="tau sweep")
    atomic_write_text(paths["markdown"], markdown_table(results, title), what="tau sweep table")
    plot_metrics_vs_tau(results, paths["metrics_plot"])
    plot_utilization_vs_tau(results, paths["utilization_plot"])
    return paths

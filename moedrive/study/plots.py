"""The study's plots: DS / SR per variant and against tau with their 95% intervals, U(x) reliability, and the
contrasts against the training-set size (``--scales``)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from moedrive.evaluation.figures import pyplot, save_figure
from moedrive.evaluation.tables import VARIANT_TITLES


def _err(entry: Mapping[str, float]) -> tuple[float, float]:
    # error-bar lengths; an interval holds its estimate (stats.wilson), the clip only guards matplotlib
    return max(0.0, entry["mean"] - entry["lo"]), max(0.0, entry["hi"] - entry["mean"])


def _save(plt: Any, fig: Any, path: Path) -> None:
    """Lay the figure out, write it atomically (:func:`save_figure`) and free it."""
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def plot_variants(report: Mapping[str, Any], path: Path) -> None:
    """DS and SR per variant with their 95% intervals (and the two reference policies)."""
    plt = pyplot()
    rows = {**report["references"], **report["variants"]}
    names = list(rows)
    x = np.arange(len(names))
    fig, ax = plt.subplots(figsize=(max(5, 1.3 * len(names)), 3.4), dpi=120)
    for offset, key, label in (
        (-0.18, "driving_score", "Driving Score"),
        (0.18, "success_rate", "Success Rate (%)"),
    ):
        means = [rows[n][key]["mean"] for n in names]
        errs = np.array([_err(rows[n][key]) for n in names]).T
        ax.bar(x + offset, means, width=0.36, yerr=errs, capsize=3, label=label)
    ax.set_xticks(x, [VARIANT_TITLES.get(n, n).split(" (")[0] for n in names], rotation=15, fontsize=7)
    ax.set_ylim(0, 105)
    ax.set_ylabel("score (95% CI)")
    ax.set_title("Closed loop per variant: mean over seeds and routes")
    ax.legend(fontsize=7)
    ax.grid(axis="y", alpha=0.3)
    _save(plt, fig, path)


def plot_tau(curve: Sequence[Mapping[str, Any]], path: Path) -> None:
    """GEMINUS DS / SR against tau with 95% intervals (the paper's Fig. 5 with error bars)."""
    plt = pyplot()
    taus = [p["tau"] for p in curve]
    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=120)
    for key, style, label in (
        ("driving_score", "o-", "Driving Score"),
        ("success_rate", "s--", "Success Rate (%)"),
    ):
        means = [p[key]["mean"] for p in curve]
        errs = np.array([_err(p[key]) for p in curve]).T
        ax.errorbar(taus, means, yerr=errs, fmt=style, capsize=3, label=label)
    ax.set_xlabel("uncertainty threshold tau")
    ax.set_ylabel("score (95% CI)")
    ax.set_ylim(0, 105)
    ax.set_title("GEMINUS closed loop vs tau")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=7)
    _save(plt, fig, path)


def plot_uncertainty(analysis: Mapping[str, Any], path: Path) -> None:
    """Reliability-style plot: mean L2 of each expert per U(x) bin, and the frame count per bin."""
    plt = pyplot()
    bins = [b for b in analysis["bins"] if b["frames"]]
    centres = [(b["lo"] + b["hi"]) / 2 for b in bins]
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(6, 4.6), dpi=120, sharex=True, height_ratios=[3, 1])
    for name in analysis["experts"]:
        if name != "global":
            ax.plot(centres, [b["l2"][name] for b in bins], ":.", lw=1, alpha=0.7, label=name)
    ax.plot(centres, [b["l2_global"] for b in bins], "k-o", lw=2, label="Global Expert")
    ax.plot(centres, [b["l2_router_choice"] for b in bins], "r-s", lw=2, label="router's scene expert")
    if bins and "l2_label_expert" in bins[0]:
        ax.plot(centres, [b["l2_label_expert"] for b in bins], "b--^", lw=1.5, label="label's scene expert")
    ax.set_ylabel("mean L2 (m)")
    ax.set_title("Is U(x) a good signal? Expert L2 per U(x) bin (validation frames)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6, ncol=2)
    ax2.bar(centres, [b["frames"] for b in bins], width=0.8 / max(len(analysis["bins"]), 1))
    ax2.set_xlabel("router uncertainty U(x)")
    ax2.set_ylabel("frames")
    ax2.set_xlim(0, 1)
    _save(plt, fig, path)


def plot_scales(summary: Mapping[str, Any], contrasts: Sequence[str], path: Path) -> None:
    """The ``contrasts`` of each scale of ``scales.json`` against the scale, with their 95% intervals."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=120)
    xs = [r["scale"] for r in summary["scales"]]
    for offset, name in zip((-0.04, 0.04), contrasts):
        pts = [(x, r["contrasts"][name]) for x, r in zip(xs, summary["scales"]) if name in r["contrasts"]]
        if not pts:
            continue
        errs = np.array([_err(entry) for _, entry in pts]).T
        ax.errorbar(
            [x * (1 + offset) for x, _ in pts], [e["mean"] for _, e in pts], yerr=errs, marker="o", capsize=3,
            label=name,
        )  # fmt: skip
    ax.axhline(0.0, color="grey", lw=0.8)
    ax.set_xscale("log")
    ax.set_xticks(xs, [f"{x}x" for x in xs])
    ax.set_xlabel("training clips per scenario type (x the default)")
    ax.set_ylabel("DS difference (95% CI)")
    ax.set_title("The gap against the training-set size")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    _save(plt, fig, path)


def plot_budget(budget: Mapping[str, Any], path: Path) -> None:
    """Each variant's calibration DS against the candidate epochs, its chosen budget ringed (the budget stage)."""
    plt = pyplot()
    candidates = list(budget["candidates"])
    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=120)
    for variant, entry in budget["variants"].items():
        ds = [entry["calibration"][str(e)]["driving_score"] for e in candidates]
        (line,) = ax.plot(candidates, ds, "o-", label=VARIANT_TITLES.get(variant, variant).split(" (")[0])
        chosen = entry["chosen_epochs"]
        ax.plot([chosen], [ds[candidates.index(chosen)]], "o", ms=12, mfc="none", color=line.get_color())
    ax.set_xticks(candidates)
    ax.set_xlabel("epochs (candidate budget)")
    ax.set_ylabel("calibration DS")
    seeds = ", ".join(map(str, budget["seeds"]))
    ax.set_title(
        f"Budget: {budget['routes']} calibration routes, seed(s) {seeds}; ringed = chosen", fontsize=9
    )
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    _save(plt, fig, path)

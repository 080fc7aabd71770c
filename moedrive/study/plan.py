"""``moedrive study --plan``: the power of a design from variance components, and the time it will take."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

from moedrive.study.controls import subset_types
from moedrive.study.training import fail
from moedrive.subsets import EMBEDDED_SCENARIO_TYPE_SUBSETS

N_TYPES = len(EMBEDDED_SCENARIO_TYPE_SUBSETS)
"""Scenario types of the embedded suite: a study drives ``--routes-per-type`` routes of each."""

# CPU-seconds measured on this project's 2-core x86_64 machines (docs/study.md, "Cost and defaults")
FIT_STARTUP_CPU_S = 9.0
# per sample and epoch, refitted from the study of a2b3bde (channels-last fits, docs/study.md): its 24 fits (12 of
# 5 and 12 of 10 epochs, 3000 samples, one validation pass over ~1870 frames each) took 23.3 min of wall time,
# two one-thread jobs at a time (the fixed-budget study before it: 0.0059, contiguous layout, another day)
FIT_CPU_S_PER_SAMPLE_EPOCH = 0.0044
ROUTE_CPU_S = {"planner": 0.7, "expert": 0.6, "zero": 0.2}  # planner: lock-step batches of 10 (docs/study.md)
VAL_FRAMES_PER_CLIP = 170


def estimate_minutes(args: argparse.Namespace) -> dict[str, float]:
    """Rough wall minutes per stage on an idle machine with ``os.cpu_count()`` cores (the unit costs above); with
    several candidate budgets (:mod:`moedrive.study.budget`) the worst case: every variant chooses the most epochs."""
    cores = max(1, min(os.cpu_count() or 1, args.workers))
    candidates = list(args.budget_epoch_list)
    budget_seeds = list(getattr(args, "budget_seed_list", [])) if len(candidates) > 1 else []
    n_var = len(args.variant_list)
    val = min(args.max_samples, N_TYPES * args.val_routes_per_type * VAL_FRAMES_PER_CLIP)

    def fit(epochs: int) -> float:
        return FIT_STARTUP_CPU_S + (epochs * args.max_samples + val) * FIT_CPU_S_PER_SAMPLE_EPOCH  # val: once

    n_rest = len([s for s in args.seed_list if s not in budget_seeds])
    train_cpu = n_var * (n_rest * fit(max(candidates)) + len(budget_seeds) * sum(fit(e) for e in candidates))
    routes = N_TYPES * args.routes_per_type
    n_runs = n_var * len(args.seed_list)
    n_tau = len(args.tau_list) * len(args.tau_seed_list) if "geminus" in args.variant_list else 0
    forced = getattr(args, "forced_seed_list", [])
    n_forced = len(forced) * (("scenario_moe" in args.variant_list) + 2 * ("geminus" in args.variant_list))
    if "geminus" in args.variant_list and any(tau == 0.0 for tau in args.tau_list):
        n_forced -= len(set(forced) & set(args.tau_seed_list))  # forced global = the tau-0 drive (study.cli)
    drive_cpu = routes * ((n_runs + n_tau + n_forced) * ROUTE_CPU_S["planner"])
    calibration = (
        N_TYPES * getattr(args, "budget_routes_per_type", 0) * n_var * len(budget_seeds) * len(candidates)
    )
    drive_cpu += calibration * ROUTE_CPU_S["planner"]
    if not args.no_references:
        drive_cpu += routes * (ROUTE_CPU_S["expert"] + ROUTE_CPU_S["zero"])
    # the one-subset controls (moedrive.study.controls): a fit per subset and forced seed (at most the sample cap),
    # driven over its subset's types
    for subset in getattr(args, "subset_control_list", []):
        types = subset_types(subset, list(EMBEDDED_SCENARIO_TYPE_SUBSETS))
        train_cpu += len(forced) * fit(max(candidates))
        drive_cpu += len(forced) * len(types) * args.routes_per_type * ROUTE_CPU_S["planner"]
    return {"train": train_cpu / cores / 60, "closed loop": drive_cpu / cores / 60}


def plan_components(plan_from: str | None) -> tuple[dict[str, float], str]:
    """The DS variance components a plan uses: a previous study's ``report.json``, else the defaults."""
    from moedrive.study.stats import DEFAULT_COMPONENTS

    if plan_from is None:
        return dict(DEFAULT_COMPONENTS), "defaults (the first default study's split, docs/study.md)"
    path = Path(plan_from) / "report.json"
    try:
        report = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise fail(f"--plan-from {plan_from}: cannot read {path} ({exc})") from None
    comps = (report.get("components") or {}).get("driving_score")
    keys = ("model", "route_x_variant", "residual")
    if not isinstance(comps, dict) or any(not isinstance(comps.get(k), (int, float)) for k in keys):
        raise fail(
            f"--plan-from {plan_from}: {path} has no components.driving_score with {', '.join(keys)} "
            "(written by a study before issue 17?)"
        )
    return {k: float(v) for k, v in comps.items()}, str(path)


def plan(args: argparse.Namespace) -> dict[str, Any]:
    """The power of the planned design (seeds x routes) from the components, and the time estimate."""
    from moedrive.study.stats import power_analysis

    comps, source = plan_components(args.plan_from)
    n_seeds, routes = len(args.seed_list), N_TYPES * args.routes_per_type
    if n_seeds < 2:
        raise fail("--plan needs 2+ --seeds (one seed has no seed variance)")
    power = power_analysis(comps, n_seeds, routes, N_TYPES if args.routes_per_type > 1 else 1,
                           n_var=max(2, len(args.variant_list)))  # fmt: skip
    return {"components": comps, "source": source, "power": power, "estimate_min": estimate_minutes(args)}


def print_plan(p: dict[str, Any]) -> None:
    from moedrive.study.markdown import power_text

    c = p["components"]
    print(
        f"[study] plan from {p['source']}: DS^2 components model {c['model']:.1f}, route x variant "
        f"{c['route_x_variant']:.1f}, residual {c['residual']:.1f}",
        flush=True,
    )
    print(f"[study] power: {power_text(p['power']).replace('**', '')}", flush=True)
    est = p["estimate_min"]
    print(
        f"[study] estimate on an idle machine: train ~{est['train']:.0f} min, closed loop ~{est['closed loop']:.0f} min",
        flush=True,
    )

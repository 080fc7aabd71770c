"""The study's training budget: the epochs of every variant chosen the same way, on calibration routes (issue 22).

The embedded recipe (:mod:`moedrive.pipeline.recipe`, 5 epochs) was tuned on SingleExpert alone, and a scene
expert of a scenario-routed model sees about a fifth of the samples SingleExpert sees: one budget for all
favours the variant it was tuned on. So the study trains every variant at each candidate budget
(``--budget-epochs``, default 5,10) with the budget seeds (``--budget-seeds``, default the first seed), drives
each of those fits over the calibration routes (``--budget-routes-per-type`` per scenario type from index
:data:`CALIBRATION_FIRST_INDEX`: never the held-out routes, never recorded), and trains every other seed of a
variant at that variant's best candidate: the highest mean Driving Score, the fewer epochs on a tie. The budget
seeds' fits at the chosen budget are the study's fits of those seeds, so the stage costs the other candidates'
fits and the calibration drives. The sample cap (``--max-samples``) is the same for every variant; the data
size is the axis of ``--scales``.

A single candidate (``--epochs N``) is a fixed budget: no calibration, and the report says so.

``report.json``'s ``budget`` holds the rule, the candidates, the seeds and routes of the selection, each
variant's calibration DS and SR per candidate and the chosen epochs, with the chosen candidate's paired
difference from the fewest epochs (one seed: conditional on those fits, route-only).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from moedrive.pipeline import stages
from moedrive.study.driving import chunk_tasks
from moedrive.study.stats import model_label

CALIBRATION_FIRST_INDEX = 3000
"""Calibration routes start at index 3000 of each type (the recipe's and the signed junction's calibration
routes, docs/study.md): the study's held-out routes are 2000.., recording uses 0.., the demo 1000.."""

RULE = "the highest mean calibration DS over the budget seeds' fits; on a tie, the fewer epochs"

TrainFn = Callable[..., dict[tuple[str, int], Path]]


def runs_dir_for(out: Path, epochs: int) -> Path:
    """The sweep folder of every fit trained for ``epochs`` epochs (candidates and study fits alike)."""
    return Path(out) / "runs" / f"e{epochs}"


def candidate_label(variant: str, seed: int, epochs: int) -> str:
    """The key of a candidate fit's calibration results: ``geminus,seed=0,epochs=10``."""
    return f"{model_label(variant, seed)},epochs={epochs}"


def choose(mean_ds: Mapping[int, float]) -> int:
    """The chosen epochs: the highest mean DS, the fewer epochs on a tie (:data:`RULE`)."""
    if not mean_ds:
        raise ValueError("no candidate budget to choose from")
    best = max(mean_ds.values())
    return min(e for e, v in mean_ds.items() if v == best)


def calibration_tasks(
    args: argparse.Namespace, candidates: Mapping[tuple[str, int, int], Path], loop_dir: Path
) -> tuple[list[dict[str, Any]], list]:
    """One closed-loop chunk per (candidate fit, scenario type) over the calibration routes."""
    from moedrive.sim.scenarios import suite

    routes = suite(args.budget_routes_per_type, base_seed=args.data_seed, first_index=CALIBRATION_FIRST_INDEX)
    models = [
        {
            "label": candidate_label(variant, seed, epochs),
            "kind": "planner",
            "ckpt": str(folder / "checkpoints" / "last.ckpt"),
        }
        for (variant, seed, epochs), folder in candidates.items()
    ]
    tasks, _ = chunk_tasks(models, routes, loop_dir, args.drive_batch)
    return tasks, routes


def summarize(
    records: Mapping[str, Sequence[Mapping[str, Any]]],
    routes: Sequence[Any],
    variants: Sequence[str],
    seeds: Sequence[int],
    candidates: Sequence[int],
) -> dict[str, dict[str, Any]]:
    """Per variant: each candidate's calibration DS / SR (mean over the budget seeds' fits and the routes), the
    chosen epochs (:func:`choose`) and the chosen candidate's paired difference from the fewest epochs."""
    from moedrive.study.report import route_scores
    from moedrive.study.stats import paired_difference

    strata = [r.sim_type for r in routes]
    out: dict[str, dict[str, Any]] = {}
    for variant in variants:
        ds, sr = {}, {}
        for epochs in candidates:
            per_seed = [route_scores(records[candidate_label(variant, s, epochs)]) for s in seeds]
            ds[epochs] = np.stack([p["ds"] for p in per_seed])
            sr[epochs] = np.stack([p["success"] for p in per_seed])
        mean_ds = {e: float(m.mean()) for e, m in ds.items()}
        chosen = choose(mean_ds)
        entry: dict[str, Any] = {
            "chosen_epochs": chosen,
            "calibration": {
                str(e): {"driving_score": mean_ds[e], "success_rate": float(sr[e].mean())} for e in candidates
            },
        }
        fewest = min(candidates)
        if chosen != fewest:
            diff = paired_difference(ds[chosen], ds[fewest], strata)
            entry["gain_over_fewest"] = {k: diff[k] for k in ("mean", "lo", "hi", "p")}
            entry["gain_over_fewest"]["method"] = (
                "t over the calibration routes, paired by route, Satterthwaite df; two fits per budget seed (one "
                "per candidate), so "
                + (
                    "route-only: conditional on these fits"
                    if len(seeds) == 1
                    else "the seed component of the difference estimated from the budget seeds"
                )
            )
        out[variant] = entry
    return out


def select_budget(
    args: argparse.Namespace, data_dir: Path, out: Path, train: TrainFn
) -> tuple[dict[str, int], dict[tuple[str, int], Path], dict[str, Any]]:
    """The budget stage: ``({variant: epochs}, {(variant, budget seed): fit at the chosen epochs}, record)``.

    ``train(args, data_dir, runs_dir, variants, seeds, epochs)`` trains (or reuses) fits; with one candidate it is
    not called here (a fixed budget: the study trains every seed at it)."""
    candidates = list(args.budget_epoch_list)
    record: dict[str, Any] = {
        "candidates": candidates,
        "max_samples": args.max_samples,
        "sample_cap": "the same for every variant (--max-samples); the data size is the axis of --scales",
    }
    if len(candidates) == 1:
        record.update(method="fixed", rule=f"{candidates[0]} epochs for every variant (one candidate)")
        return {v: candidates[0] for v in args.variant_list}, {}, record
    seeds = list(args.budget_seed_list)
    fits: dict[tuple[str, int, int], Path] = {}
    for epochs in candidates:
        print(f"[study] budget: {epochs} epochs for seeds {','.join(map(str, seeds))}", flush=True)
        found = train(args, data_dir, runs_dir_for(out, epochs), args.variant_list, seeds, epochs)
        fits.update({(v, s, epochs): folder for (v, s), folder in found.items()})
    tasks, routes = calibration_tasks(args, fits, out / "budget" / "closed_loop")
    print(f"[study] budget: {len(fits)} candidate fits over {len(routes)} calibration routes", flush=True)
    results = stages.drive(tasks, args.workers)
    labels = sorted({t["label"] for t in tasks})
    records = {label: stages.merged_records(results, label, routes) for label in labels}
    per_variant = summarize(records, routes, args.variant_list, seeds, candidates)
    chosen = {v: per_variant[v]["chosen_epochs"] for v in args.variant_list}
    for v in args.variant_list:
        cells = ", ".join(
            f"{e} ep {per_variant[v]['calibration'][str(e)]['driving_score']:.1f}" for e in candidates
        )
        print(f"[study] budget: {v}: calibration DS {cells} -> {chosen[v]} epochs", flush=True)
    record.update(
        method="selected on calibration routes",
        rule=RULE,
        seeds=seeds,
        routes=len(routes),
        routes_per_type=args.budget_routes_per_type,
        first_index=CALIBRATION_FIRST_INDEX,
        variants=per_variant,
    )
    runs = {(v, s): fits[(v, s, chosen[v])] for v in args.variant_list for s in seeds}
    return chosen, runs, record


def train_at_budget(
    args: argparse.Namespace,
    data_dir: Path,
    out: Path,
    budget: Mapping[str, int],
    done: Mapping[tuple[str, int], Path],
    train: TrainFn,
) -> dict[tuple[str, int], Path]:
    """Every (variant, seed) of the study at its variant's epochs: the fits in ``done`` (the budget stage's) kept,
    the rest trained in one multirun per distinct epochs value; in the order variants x seeds."""
    runs = dict(done)
    for epochs in sorted(set(budget.values())):
        group = [v for v in args.variant_list if budget[v] == epochs]
        seeds = [s for s in args.seed_list if any((v, s) not in runs for v in group)]
        if seeds:
            runs.update(train(args, data_dir, runs_dir_for(out, epochs), group, seeds, epochs))
    return {(v, s): runs[(v, s)] for v in args.variant_list for s in args.seed_list}

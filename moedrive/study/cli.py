"""``moedrive study`` (``make study``): seeds x variants, driven closed loop on the same held-out routes, with intervals.

1. record expert demonstrations in the embedded simulator (resumes: complete clips are kept);
2. train every variant with every seed in ONE Hydra multirun
   (``moedrive fit -m experiment=a,b,... seed=0,1,2 data=embedded ... hydra.sweep.dir=<out>/runs``);
   a run folder that already holds the finished run with the same settings is reused (no multirun at all when
   every one does; otherwise the run-folder rules resume equal configs);
3. drive every trained model, GEMINUS also at several thresholds tau, the privileged expert and a zero policy
   over the same held-out routes (``suite(first_index=...)``, disjoint from the recorded ones), in parallel
   processes; one results file per (model, scenario type), reused when it is complete for the same checkpoint;
   the scenario-routed models of ``--forced-seeds`` also with each route's scene expert forced, and GEMINUS's
   Global Expert forced (:mod:`moedrive.study.forced`);
4. U(x) against each expert's L2 on the validation clips (every GEMINUS seed);
5. statistics (``moedrive.study.stats``) and ``<out>/report.md`` / ``report.json`` / plots
   (``moedrive.study.report``).

See docs/study.md for the method, the defaults and their cost.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

from moedrive.pipeline import stages
from moedrive.study.budget import select_budget, train_at_budget
from moedrive.study.controls import control_models, parse_controls, train_controls
from moedrive.study.driving import chunk_tasks
from moedrive.study.plan import N_TYPES, estimate_minutes, plan, print_plan
from moedrive.study.stats import model_label
from moedrive.study.training import PROG, fit_overrides, fit_threads, train

PAPER_VARIANTS = ("single_expert", "vanilla_moe", "scenario_moe", "geminus")
OPTIONAL_VARIANTS = ("geminus_lora",)
LAUNCHERS = ("basic", "joblib", "slurm")
HELD_OUT_FIRST_INDEX = 2000
"""Study routes start at index 2000 of each type: recording uses 0.., ``moedrive drive`` 500.., the demo 1000..,
the budget's calibration routes 3000.. (:data:`moedrive.study.budget.CALIBRATION_FIRST_INDEX`)."""
DEFAULT_BUDGET_EPOCHS = "5,10"


def _csv(text: str, cast, what: str) -> list:
    try:
        values = [cast(x.strip()) for x in str(text).split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"--{what} {text!r}: expected comma-separated values") from None
    if len(set(values)) != len(values):
        raise ValueError(f"--{what} {text!r}: a value is repeated")
    return values


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="moedrive study", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", default="outputs/study", help="output folder (default: outputs/study)")
    parser.add_argument("--seeds", default="0,1,2,3,4", help="training seeds (default: 0,1,2,3,4)")
    parser.add_argument(
        "--variants",
        default=",".join(PAPER_VARIANTS),
        help=f"experiments to train (default: the paper's four; also: {', '.join(OPTIONAL_VARIANTS)})",
    )
    parser.add_argument(
        "--routes-per-type",
        type=int,
        default=10,
        help="held-out routes per scenario type (default 10: 110 routes, issue 13's minimum of 100)",
    )
    parser.add_argument("--first-index", type=int, default=HELD_OUT_FIRST_INDEX, help="held-out route index")
    parser.add_argument(
        "--epochs",
        type=int,
        default=None,
        help="a fixed budget: every variant trained this many epochs, no calibration (default: --budget-epochs)",
    )
    parser.add_argument(
        "--budget-epochs",
        default=None,
        metavar="E1,E2,...",
        help="candidate epochs; each variant's is chosen on calibration routes (default 5,10; docs/study.md)",
    )
    parser.add_argument(
        "--budget-seeds",
        default=None,
        help="seeds whose fits choose the budget, at every candidate (default: the first of --seeds)",
    )
    parser.add_argument(
        "--budget-routes-per-type",
        type=int,
        default=3,
        help="calibration routes per scenario type that choose the budget (index 3000..; default 3)",
    )
    parser.add_argument(
        "--train-routes-per-type",
        type=int,
        default=6,
        help="recorded expert clips per type (validation included)",
    )
    parser.add_argument(
        "--val-routes-per-type",
        type=int,
        default=1,
        help="of those, the validation clips per type (default 1)",
    )
    parser.add_argument("--data-seed", type=int, default=0, help="seed of the recorded routes")
    parser.add_argument(
        "--max-samples", type=int, default=3000, help="samples per split, evenly spread (default 3000)"
    )
    parser.add_argument(
        "--taus",
        default="0.0,1.01",
        help="extra GEMINUS thresholds driven closed loop (default 0.0 = always the Global Expert, 1.01 = never; "
        "'' for none)",
    )
    parser.add_argument(
        "--tau-seeds",
        type=int,
        default=1,
        help="how many of --seeds (the first ones) are driven at the extra taus (default 1; 0: all)",
    )
    parser.add_argument(
        "--forced-seeds",
        default="0",
        help="seeds whose scenario-routed models are also driven with the router replaced: each route's scene "
        "expert, and GEMINUS's Global Expert (the forced rows and the expert x subset matrix; default 0, the "
        "first seed; e.g. 0,1 for two; '' for none)",
    )
    parser.add_argument(
        "--subset-controls",
        default="",
        metavar="SUBSETS",
        help="also train SingleExpert on each named subset's clips only (the --forced-seeds) and drive it over that "
        "subset's scenario types: the one-subset control (e.g. merging; default '' for none)",
    )
    parser.add_argument(
        "--launcher", choices=LAUNCHERS, default="joblib", help="Hydra launcher of the fits (default joblib)"
    )
    parser.add_argument(
        "--workers", type=int, default=2, help="parallel processes (recording, fits, driving)"
    )
    parser.add_argument("--no-references", action="store_true", help="skip the expert / zero-policy rows")
    parser.add_argument(
        "--allow-collapse",
        action="store_true",
        help="accept a collapsed gate (one expert above 90%% of a model's closed-loop frames) with a warning; "
        "without it the study writes the report and exits 3",
    )
    parser.add_argument(
        "--drive-batch",
        type=int,
        default=10,
        help="routes of a chunk driven in lock-step, one batched network call per step (default 10; 1: one by one)",
    )
    parser.add_argument("--bins", type=int, default=10, help="U(x) bins of the reliability analysis")
    parser.add_argument(
        "--resamples",
        type=int,
        default=4999,
        help="bootstrap resamples of the U(x) rank correlation (over clips)",
    )
    parser.add_argument(
        "--plan",
        action="store_true",
        help="print the power of this design and the time estimate, then stop (nothing is trained)",
    )
    parser.add_argument(
        "--plan-from",
        metavar="DIR",
        default=None,
        help="with --plan: the variance components of a previous study's DIR/report.json (default: the README's)",
    )
    parser.add_argument(
        "--scales",
        default=None,
        metavar="S1,S2,...",
        help="run the study at several training-set sizes: S times the training clips per type and the sample "
        "cap, one study each in OUT/scale-<S>x, then OUT/scales.md (e.g. 1,3,9; with --plan: the cost only)",
    )
    parser.add_argument(
        "--scale-seeds",
        action="append",
        default=[],
        metavar="SCALE:SEEDS",
        help="with --scales: the seeds of one scale when fewer than --seeds (repeatable), e.g. 9:0,1",
    )
    parser.add_argument(
        "--fit-override",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="extra Hydra override for every fit (repeatable), e.g. model/image_encoder=test_resnet",
    )
    args = parser.parse_args(argv)
    try:
        args.seed_list = _csv(args.seeds, int, "seeds")
        args.variant_list = _csv(args.variants, str, "variants")
        args.tau_list = _csv(args.taus, float, "taus")
        args.forced_seed_list = _csv(args.forced_seeds, int, "forced-seeds")
        args.subset_control_list = parse_controls(args.subset_controls)
    except ValueError as exc:
        parser.error(str(exc))
    known = _known_experiments()
    for v in args.variant_list:
        if v not in known:
            parser.error(f"--variants: unknown experiment {v!r}; known: {', '.join(sorted(known))}")
    if args.epochs is not None and args.budget_epochs is not None:
        parser.error("--epochs (a fixed budget) and --budget-epochs (candidates) exclude each other")
    try:
        if args.epochs is not None:
            args.budget_epoch_list = [args.epochs]
        else:
            args.budget_epoch_list = sorted(
                _csv(args.budget_epochs or DEFAULT_BUDGET_EPOCHS, int, "budget-epochs")
            )
        args.budget_seed_list = (
            _csv(args.budget_seeds, int, "budget-seeds") if args.budget_seeds else args.seed_list[:1]
        )
    except ValueError as exc:
        parser.error(str(exc))
    if not args.budget_epoch_list or min(args.budget_epoch_list) < 1:
        parser.error(f"--budget-epochs {args.budget_epochs!r}: positive integers, e.g. 5,10")
    if any(s not in args.seed_list for s in args.budget_seed_list) or not args.budget_seed_list:
        parser.error(f"--budget-seeds {args.budget_seeds!r}: one or more of --seeds {args.seeds!r}")
    stray = [s for s in args.forced_seed_list if s not in args.seed_list]
    if stray:
        parser.error(f"--forced-seeds {args.forced_seeds!r}: {stray} not among --seeds {args.seeds!r}")
    if args.subset_control_list and ("single_expert" not in args.variant_list or not args.forced_seed_list):
        parser.error("--subset-controls needs single_expert among --variants and one or more --forced-seeds")
    if args.tau_seeds < 0:
        parser.error(f"--tau-seeds must be >= 0, got {args.tau_seeds}")
    args.tau_seed_list = list(args.seed_list[: args.tau_seeds] if args.tau_seeds else args.seed_list)
    args.scale_list, args.scale_seed_map = None, {}
    if args.scales is not None:
        from moedrive.study.scales import parse_scale_seeds, parse_scales

        args.scale_list = parse_scales(args.scales)
        args.scale_seed_map = parse_scale_seeds(args.scale_seeds, args.scale_list)
    elif args.scale_seeds:
        parser.error("--scale-seeds needs --scales")
    if not args.seed_list or not args.variant_list:
        parser.error("--seeds and --variants need at least one value each")
    if args.taus.strip() and "geminus" not in args.variant_list:
        parser.error("--taus needs geminus among --variants (pass --taus '' otherwise)")
    for tau in args.tau_list:
        if not tau >= 0.0:
            parser.error(f"--taus: {tau} must be >= 0")
    for key in ("routes_per_type", "budget_routes_per_type", "train_routes_per_type", "max_samples", "workers",
                "bins"):  # fmt: skip
        if getattr(args, key) < 1:
            parser.error(f"--{key.replace('_', '-')} must be >= 1, got {getattr(args, key)}")
    if args.val_routes_per_type < 1 or args.val_routes_per_type >= args.train_routes_per_type:
        parser.error(
            f"--val-routes-per-type {args.val_routes_per_type} must be >= 1 and below --train-routes-per-type "
            f"{args.train_routes_per_type} (the validation clips are the last recorded clips of each type)"
        )
    if args.first_index < args.train_routes_per_type * 2 + args.val_routes_per_type * 2:
        parser.error(
            "--first-index overlaps the recorded routes (recording may use indices up to 2 x per type)"
        )
    from moedrive.study.budget import CALIBRATION_FIRST_INDEX as cal

    held_out = range(args.first_index, args.first_index + args.routes_per_type)
    if len(args.budget_epoch_list) > 1 and set(held_out) & set(range(cal, cal + args.budget_routes_per_type)):
        parser.error(
            f"the held-out routes {held_out.start}..{held_out.stop - 1} overlap the budget's calibration routes "
            f"{cal}..{cal + args.budget_routes_per_type - 1} (--first-index / --routes-per-type)"
        )
    return args


def _known_experiments() -> set[str]:
    import moedrive.conf as conf

    folder = Path(conf.__file__).parent / "experiment"
    return {p.stem for p in folder.glob("*.yaml")}


# -- closed loop ----------------------------------------------------------------------------------------------
def closed_loop_tasks(
    args: argparse.Namespace,
    runs: dict[tuple[str, int], Path],
    loop_dir: Path,
    taus_default: dict[int, float],
    open_loop: dict[tuple[str, int], dict[str, Any]] | None = None,
    controls: dict[tuple[str, int], Path] | None = None,
) -> tuple[list[dict[str, Any]], list, dict[str, list]]:
    """(chunk tasks, routes, {model label: its routes}, {label: label driven for it}): one chunk per (model,
    scenario type); the forced rows (:mod:`moedrive.study.forced`) for the models of ``--forced-seeds`` whose
    experts (``open_loop``) allow them; the one-subset controls (:mod:`moedrive.study.controls`) over their
    subset's types only.

    GEMINUS with its Global Expert forced is GEMINUS at tau = 0 (``U(x) >= 0`` sends every frame there): where
    the same checkpoint drives at tau 0 anyway, its forced-global row is that drive (``same_as``), not a second
    one (the same frames, the same results to the bit)."""
    from moedrive.sim.scenarios import suite
    from moedrive.study.forced import forced_models

    routes = suite(args.routes_per_type, base_seed=args.data_seed, first_index=args.first_index)
    models: list[dict[str, Any]] = []
    if not args.no_references:
        models += [{"label": "expert", "kind": "expert"}, {"label": "zero_policy", "kind": "zero"}]
    at_tau_zero: dict[str, str] = {}  # checkpoint -> the label of its drive at tau 0, where it has one
    for (variant, seed), folder in runs.items():
        ckpt = str(folder / "checkpoints" / "last.ckpt")
        models.append({"label": model_label(variant, seed), "kind": "planner", "ckpt": ckpt})
        if variant != "geminus":
            continue
        if taus_default.get(seed) == 0.0:
            at_tau_zero[ckpt] = model_label(variant, seed)
        for tau in args.tau_list if seed in args.tau_seed_list else []:
            if math.isclose(tau, taus_default.get(seed, float("nan"))):
                continue  # the default-tau run above is that point
            models.append(
                {"label": model_label(variant, seed, tau), "kind": "planner", "ckpt": ckpt, "tau": tau}
            )
            if tau == 0.0:
                at_tau_zero[ckpt] = model_label(variant, seed, tau)
    same_as: dict[str, str] = {}
    for model in forced_models(runs, open_loop, args.forced_seed_list) if open_loop is not None else []:
        twin = at_tau_zero.get(model["ckpt"]) if model["force_expert"] == "global" else None
        if twin is None:
            models.append(model)
        else:
            same_as[model["label"]] = twin
    models += control_models(controls or {}, list(dict.fromkeys(r.sim_type for r in routes)))
    tasks, model_routes = chunk_tasks(models, routes, loop_dir, args.drive_batch)
    model_routes.update({label: model_routes[twin] for label, twin in same_as.items()})
    return tasks, routes, model_routes, same_as


# -- main -----------------------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.scales:
        from moedrive.study.scales import run_scales

        return run_scales(args, run_study)
    if args.plan:
        print_plan(plan(args))
        return 0
    return run_study(args)


def run_study(args: argparse.Namespace) -> int:
    """One study with parsed settings (steps 1-5 of the module docstring); its exit status."""
    os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
    from moedrive.study import report as study_report
    from moedrive.study.uncertainty import reliability

    out = Path(args.out).resolve()
    data_dir, loop_dir = out / "data", out / "closed_loop"
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    start = time.perf_counter()
    n_runs = len(args.variant_list) * len(args.seed_list)
    print(
        f"[study] {len(args.variant_list)} variants x {len(args.seed_list)} seeds = {n_runs} trained models, "
        f"{N_TYPES * args.routes_per_type} held-out routes, taus {args.tau_list or '-'}; output {out}",
        flush=True,
    )

    if len(args.seed_list) > 1:
        print_plan(plan(args))  # the power of this design, then the time estimate
    else:
        est = estimate_minutes(args)
        print(
            f"[study] estimate on an idle machine: train ~{est['train']:.0f} min, closed loop "
            f"~{est['closed loop']:.0f} min",
            flush=True,
        )
    print("[study] (the progress bars below give the time left as measured)", flush=True)

    # 1. demonstrations ---------------------------------------------------------------------------------------
    t = time.perf_counter()
    summary = stages.record(
        PROG, data_dir, args.train_routes_per_type, seed=args.data_seed,
        val_routes_per_type=args.val_routes_per_type, workers=args.workers,
    )  # fmt: skip
    timings["record + index"] = time.perf_counter() - t

    # 2. the budget (candidates on calibration routes), then every seed at its variant's budget -------------------
    t = time.perf_counter()
    budget_epochs, budget_runs, budget = select_budget(args, data_dir, out, train)
    timings["budget"] = time.perf_counter() - t
    t = time.perf_counter()
    runs = train_at_budget(args, data_dir, out, budget_epochs, budget_runs, train)
    controls = {}
    if args.subset_control_list:
        controls = train_controls(args, data_dir, out, budget_epochs["single_expert"], train)
    timings["train"] = time.perf_counter() - t
    open_loop = {key: json.loads((folder / "metrics.json").read_text()) for key, folder in runs.items()}
    taus_default = {
        s: float(m.get("tau"))
        for (v, s), m in open_loop.items()
        if v == "geminus" and m.get("tau") is not None
    }

    # 3. closed loop ------------------------------------------------------------------------------------------
    t = time.perf_counter()
    tasks, routes, model_routes, same_as = closed_loop_tasks(
        args, runs, loop_dir, taus_default, open_loop, controls
    )
    results = stages.drive(tasks, args.workers)
    records = {
        label: stages.merged_records(results, same_as.get(label, label), own)
        for label, own in model_routes.items()
    }
    timings["closed loop"] = time.perf_counter() - t

    # 4. U(x) against each expert's L2 ------------------------------------------------------------------------
    t = time.perf_counter()
    geminus_runs = {s: folder for (v, s), folder in runs.items() if v == "geminus"}
    uncertainty = None
    if geminus_runs:
        uncertainty = reliability(
            [folder / "checkpoints" / "last.ckpt" for folder in geminus_runs.values()],
            bins=args.bins,
            n_resamples=args.resamples,
        )
    timings["U(x) analysis"] = time.perf_counter() - t

    # 5. statistics and report --------------------------------------------------------------------------------
    t = time.perf_counter()
    settings = {
        "variants": args.variant_list,
        "seeds": args.seed_list,
        "routes_per_type": args.routes_per_type,
        "routes": len(routes),
        "first_index": args.first_index,
        "epochs": budget_epochs,
        "max_samples": args.max_samples,
        "train_routes_per_type": args.train_routes_per_type,
        "val_routes_per_type": args.val_routes_per_type,
        "train_clips": summary.get("train_clips"),
        "val_clips": summary.get("val_clips"),
        "taus": args.tau_list,
        "tau_seeds": args.tau_seed_list,
        "forced_seeds": args.forced_seed_list,
        "subset_controls": args.subset_control_list,
        "default_tau": sorted(set(taus_default.values())),
        "launcher": args.launcher,
        "workers": args.workers,
        "fit_threads": fit_threads(args),
        "fit_overrides": fit_overrides(args, data_dir),  # and each budget's recipe (fit_recipe)
        "resamples": args.resamples,
        "out": str(out),
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}",
    }
    report = study_report.build_report(
        records=records,
        routes=routes,
        runs={f"{v},seed={s}": str(folder) for (v, s), folder in runs.items()},
        open_loop={model_label(v, s): m for (v, s), m in open_loop.items()},
        variants=args.variant_list,
        seeds=args.seed_list,
        taus=args.tau_list,
        tau_seeds=args.tau_seed_list,
        taus_default=taus_default,
        uncertainty=uncertainty,
        settings=settings,
        budget=budget,
        subset_controls=args.subset_control_list,
    )
    timings["statistics"] = time.perf_counter() - t
    report["settings"]["timings_s"] = {**timings, "total": time.perf_counter() - start}
    path = study_report.write(out, report)
    print(f"\n[moedrive] study report: {path}  ({(time.perf_counter() - start) / 60:.1f} min)", flush=True)
    lines, rc = collapse_verdict(report, allow=args.allow_collapse)
    for line in lines:
        print(line, file=sys.stderr)
    return rc


def collapse_verdict(report: dict[str, Any], allow: bool = False) -> tuple[list[str], int]:
    """The lines and exit status for the report's collapsed gates (``routing_balance``): a gate that sent more
    than 90% of a model's closed-loop frames to one expert makes that variant one expert, not a mixture, so the
    study exits 3 (the report is written) unless ``--allow-collapse`` accepts it (then a warning per seed)."""
    lines = []
    for variant, entry in (report.get("routing_balance") or {}).items():
        for seed in entry["collapsed_seeds"]:
            share = entry["max_share"][str(seed)]
            lines.append(
                f"moedrive study: {'warning' if allow else 'error'}: {variant} seed {seed}: one expert drove "
                f"{100 * share:.1f}% of its closed-loop frames (a collapsed gate: it drives as that expert; "
                "see report.md)"
            )
    if lines and not allow:
        lines.append(
            "moedrive study: the report is written, but a collapsed gate compares one expert, not a mixture: "
            "exit 3 (--allow-collapse accepts it)"
        )
        return lines, 3
    return lines, 0


if __name__ == "__main__":
    sys.exit(main())

"""``moedrive demo`` (``make demo``): the whole GEMINUS study on a laptop, in the embedded simulator.

1. record expert demonstrations in the Bench2Drive clip format (``moedrive sim record``);
2. train the four ablations with one Hydra multirun (``moedrive fit -m ... data=embedded``);
3. evaluate them open loop on the validation clips (``moedrive test -m ...``);
4. drive every variant, the expert and a zero-waypoint policy closed loop over held-out routes, score them the
   Bench2Drive way, and drive GEMINUS at a few thresholds tau;
5. write ``report.md`` / ``report.json`` with Table III / IV / V layouts, plots, a qualitative figure and a GIF.

Each step shows a progress bar; every number in the report comes from these runs.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from moedrive.sim.recipe import fit_recipe

VARIANTS = ("single_expert", "vanilla_moe", "scenario_moe", "geminus")
DRIVE_BATCH = 10  # routes a trained model drives in lock-step, one batched network call per step


def _moedrive(*args: str, threads: int | None = None) -> None:
    """Run a moedrive CLI verb in a subprocess (exactly the command a user would type); ``threads`` sets
    ``OMP_NUM_THREADS`` for it."""
    cmd = [sys.executable, "-m", "moedrive.cli.main", *args]
    print(
        f"\n$ {'' if threads is None else f'OMP_NUM_THREADS={threads} '}moedrive {' '.join(args)}", flush=True
    )
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    if threads is not None:
        env["OMP_NUM_THREADS"] = str(threads)
    result = subprocess.run(cmd, env=env)
    if result.returncode != 0:
        raise SystemExit(f"moedrive demo: step failed: moedrive {' '.join(args)} (exit {result.returncode})")


def _closed_loop_task(task: dict[str, Any]) -> dict[str, Any]:
    """One closed-loop evaluation (runs in a worker process)."""
    import torch

    torch.set_num_threads(1)
    from moedrive.sim.closed_loop import evaluate_suite
    from moedrive.sim.policies import policy_factory
    from moedrive.sim.scenarios import RouteSpec

    routes = [RouteSpec(**r) for r in task["routes"]]
    factory = policy_factory(task["kind"], task.get("ckpt"), task.get("tau"))
    data = evaluate_suite(factory, routes, out_json=task["out_json"], progress=False, batch=DRIVE_BATCH)
    return {
        "label": task["label"],
        "tau": task.get("tau"),
        "scores": data["b2d_scores"],  # evaluate_suite's score_results(..., abilities="embedded")
        "records": data["_checkpoint"]["records"],
    }


def _run_closed_loop(tasks: list[dict[str, Any]], workers: int) -> dict[str, dict[str, Any]]:
    from tqdm import tqdm

    from moedrive.sim.pool import imap_spawned

    results = {}
    for result in tqdm(
        imap_spawned(_closed_loop_task, tasks, workers), total=len(tasks), desc="closed loop", unit="run"
    ):
        results[result["label"]] = result
    return results


def _qualitative(ckpt: Path, routes: list, out_dir: Path) -> list:
    """One frame per ability with every expert's trajectory drawn (GEMINUS, tau = 0.5)."""
    from tqdm import tqdm

    from moedrive.evaluation.report import draw_trajectories
    from moedrive.scenarios import EMBEDDED_SCENARIO_TYPE_SUBSETS, SUBSET_TITLES, SUBSETS
    from moedrive.sim.camera import CameraConfig
    from moedrive.sim.closed_loop import EpisodeConfig, run_route
    from moedrive.sim.policies import PlannerPolicy

    policy = PlannerPolicy.from_checkpoint(str(ckpt))
    policy.all_experts = True
    camera = CameraConfig()
    panels, done = [], set()
    short = EpisodeConfig(time_limit_s=6.0)  # a frame from the first seconds of each route is enough
    for spec in tqdm(routes, desc="qualitative frames", unit="route"):
        subset = SUBSETS[EMBEDDED_SCENARIO_TYPE_SUBSETS[spec.sim_type][0]]
        if subset in done:
            continue
        frames: list = []

        def collect(env, state, frames=frames):
            if state.observation.image is not None and "all_waypoints" in state.info:
                frames.append((state.observation.image.copy(), state.info))

        run_route(spec, policy, config=short, on_step=collect)
        if not frames:
            continue
        image, info = frames[len(frames) // 2]
        trajectories = {k: __import__("numpy").asarray(v) for k, v in info["all_waypoints"].items()}
        panels.append(
            draw_trajectories(
                image, trajectories, info["expert"], camera.meters_per_pixel, camera.ego_pixel,
                title=f"{SUBSET_TITLES[subset]} ({spec.sim_type})",
            )
        )  # fmt: skip
        done.add(subset)
    return panels


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="moedrive demo", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", default="outputs/demo", help="output folder (default: outputs/demo)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--routes-per-type", type=int, default=6, help="recorded expert clips per scenario type"
    )
    parser.add_argument("--val-routes-per-type", type=int, default=1)
    parser.add_argument(
        "--eval-routes-per-type", type=int, default=2, help="held-out closed-loop routes per type"
    )
    parser.add_argument("--epochs", type=int, default=5)
    parser.add_argument(
        "--max-samples",
        type=int,
        default=4000,
        help="samples per split, evenly spread (10 Hz frames are redundant)",
    )
    parser.add_argument(
        "--taus", default="0.0,0.25,0.75,1.01", help="extra GEMINUS thresholds driven closed loop"
    )
    parser.add_argument(
        "--workers", type=int, default=2, help="parallel processes for recording and closed loop"
    )
    args = parser.parse_args(argv)

    from moedrive.evaluation.report import (
        closed_loop_utilization,
        plot_ds_vs_tau,
        plot_utilization_per_ability,
        qualitative_grid,
        write_report,
    )
    from moedrive.runs import metrics_path
    from moedrive.sim.closed_loop import EpisodeConfig
    from moedrive.sim.recorder import record_dataset
    from moedrive.sim.render import render_route_gif
    from moedrive.sim.scenarios import suite

    os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
    out = Path(args.out).resolve()
    data_dir, runs_dir, test_dir, loop_dir = out / "data", out / "runs", out / "test", out / "closed_loop"
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    start = time.perf_counter()

    # 1. demonstrations ---------------------------------------------------------------------------------------
    t = time.perf_counter()
    summary = record_dataset(
        data_dir, args.routes_per_type, seed=args.seed, val_routes_per_type=args.val_routes_per_type,
        workers=args.workers,
    )  # fmt: skip
    _moedrive(
        "data",
        "index",
        str(data_dir),
        "--val-clips",
        str(data_dir / "val_clips.txt"),
        "--scenario-table",
        "embedded",
        "--no-teacher",
        "--cache",
        "--image-size",
        "64",
        "128",
    )
    timings["record + index"] = time.perf_counter() - t

    # 2. train the four ablations in one multirun ------------------------------------------------------------
    common = [
        "data=embedded", f"data.dataset.root={data_dir}", f"data.dataset.max_samples={args.max_samples}",
        f"seed={args.seed}", "trainer.deterministic=true",
    ]  # fmt: skip
    t = time.perf_counter()
    # the variants train in parallel processes (joblib), one thread each: on 2 cores two single-thread fits
    # finish in about the time one two-thread fit takes; no loader workers (the jobs already share the cores)
    parallel = ["+launcher=joblib", f"hydra.launcher.n_jobs={args.workers}", "data.num_workers=0",
                "trainer.enable_progress_bar=false"] if args.workers > 1 else ["trainer.enable_progress_bar=true"]  # fmt: skip
    _moedrive("fit", "-m", f"experiment={','.join(VARIANTS)}", *common, *fit_recipe(args.epochs), *parallel,
              f"hydra.sweep.dir={runs_dir}", "resume=false",
              threads=max(1, (os.cpu_count() or 1) // args.workers) if args.workers > 1 else None)  # fmt: skip
    timings["train 4 variants"] = time.perf_counter() - t

    def ckpt_of(variant: str) -> Path:  # one folder per sweep job, named by the swept key
        return runs_dir / f"experiment={variant}" / "checkpoints" / "last.ckpt"

    # 3. open loop -------------------------------------------------------------------------------------------
    t = time.perf_counter()
    open_loop = {}
    for v in VARIANTS:  # each checkpoint evaluates with its own saved config
        _moedrive("test", "trainer.enable_progress_bar=false", f"ckpt_path={ckpt_of(v)}",
                  f"hydra.run.dir={test_dir / v}")  # fmt: skip
        open_loop[v] = json.loads(metrics_path(test_dir / v, "test").read_text())
    timings["open-loop test"] = time.perf_counter() - t

    # 4. closed loop -----------------------------------------------------------------------------------------
    t = time.perf_counter()
    routes = suite(args.eval_routes_per_type, base_seed=args.seed, first_index=1000)
    route_dicts = [{"sim_type": r.sim_type, "seed": r.seed, "route_id": r.route_id} for r in routes]
    taus = [float(x) for x in args.taus.split(",") if x.strip()]
    tasks = [{"label": "expert", "kind": "expert"}, {"label": "zero_policy", "kind": "zero"}]
    tasks += [{"label": v, "kind": "planner", "ckpt": str(ckpt_of(v))} for v in VARIANTS]
    tasks += [
        {"label": f"geminus_tau{tau}", "kind": "planner", "tau": tau, "ckpt": str(ckpt_of("geminus"))}
        for tau in taus
    ]  # fmt: skip
    for task in tasks:
        task["routes"] = route_dicts
        task["out_json"] = str(loop_dir / f"{task['label']}.json")
    results = _run_closed_loop(tasks, args.workers)
    timings["closed loop"] = time.perf_counter() - t

    # 5. figures and report ----------------------------------------------------------------------------------
    t = time.perf_counter()
    order = ["expert", "zero_policy", *VARIANTS]
    closed_loop = {}
    for label in order:
        scores = results[label]["scores"]
        closed_loop[label] = {
            "driving_score": scores["driving_score"],
            "success_rate": scores["success_rate"],
            "multi_ability_mean": scores["multi_ability_mean"],
            "abilities": scores["abilities"],
            "routes": scores["routes_total"],
        }
    tau_points = [(0.5, closed_loop["geminus"]["driving_score"], closed_loop["geminus"]["success_rate"])]
    tau_points += [
        (tau, results[f"geminus_tau{tau}"]["scores"]["driving_score"], results[f"geminus_tau{tau}"]["scores"]["success_rate"])
        for tau in taus
    ]  # fmt: skip
    plot_ds_vs_tau(tau_points, out / "ds_vs_tau.png")
    geminus_experts = list(open_loop["geminus"]["expert_utilization"])
    utilization = closed_loop_utilization(results["geminus"]["records"])
    plot_utilization_per_ability(utilization, geminus_experts, out / "utilization_per_ability.png")
    geminus_ckpt = ckpt_of("geminus")
    qualitative_grid(_qualitative(geminus_ckpt, routes, out), geminus_experts, out / "qualitative.png")
    from moedrive.sim.policies import PlannerPolicy

    gif_route = next(r for r in routes if r.sim_type == "SimStaticObstacle")
    print("rendering route.gif ...", flush=True)
    render_route_gif(
        gif_route, PlannerPolicy.from_checkpoint(str(geminus_ckpt)), out / "route.gif",
        config=EpisodeConfig(time_limit_s=15.0),
    )  # fmt: skip
    timings["figures"] = time.perf_counter() - t

    report = {
        "closed_loop": closed_loop,
        "open_loop": {
            v: {"l2_avg": m["l2_avg"], "router_accuracy": m["router_accuracy"], "l2": m["l2"]}
            for v, m in open_loop.items()
        },
        "tau_sweep_closed_loop": [
            {"tau": a, "driving_score": b, "success_rate": c} for a, b, c in sorted(tau_points)
        ],
        "closed_loop_utilization": utilization,
        "meta": {
            "seed": args.seed,
            "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}",
            "train_clips": summary["train_clips"],
            "val_clips": summary["val_clips"],
            "expert_failures_while_recording": len(summary["expert_failures"]),
            "epochs": args.epochs,
            "eval_routes": len(routes),
            "eval_routes_per_type": args.eval_routes_per_type,
            "wall_minutes": (time.perf_counter() - start) / 60,
            "timings": timings,
            "gif": "route.gif",
        },
    }
    report["meta"]["wall_minutes"] = (time.perf_counter() - start) / 60
    path = write_report(out, report, open_loop["geminus"])
    print(f"\n[moedrive] demo report: {path}  ({report['meta']['wall_minutes']:.1f} min)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

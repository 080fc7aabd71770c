"""``moedrive demo`` (``make demo``): the whole GEMINUS study on a laptop, in the embedded simulator.

1. record expert demonstrations in the Bench2Drive clip format (``moedrive sim record``);
2. train the four ablations with one Hydra multirun (``moedrive fit -m ... data=embedded``);
3. evaluate them open loop on the validation clips (``moedrive test -m ...``);
4. drive every variant, the expert and a zero-waypoint policy closed loop over held-out routes, score them the
   Bench2Drive way, and drive GEMINUS at a few thresholds tau;
5. write ``report.md`` / ``report.json`` with Table III / IV / V layouts, plots, a qualitative figure and a GIF.

Each step shows a progress bar; every number in the report comes from these runs. The stages are
:mod:`moedrive.pipeline.stages`, the same as ``moedrive study``'s; this module is the demo's preset of them
(sizes, overrides, the models driven) and :mod:`moedrive.evaluation.report` its report.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from moedrive.pipeline import stages
from moedrive.pipeline.recipe import fit_recipe

VARIANTS = ("single_expert", "vanilla_moe", "scenario_moe", "geminus")
DRIVE_BATCH = 10  # routes a trained model drives in lock-step, one batched network call per step
PROG = "moedrive demo"
DEFAULT_TAU = 0.5  # the threshold the "geminus" row drives at (its trained default)


def fit_args(data_dir: Path, runs_dir: Path, args: argparse.Namespace) -> list[str]:
    """``moedrive fit -m`` of the four ablations in one multirun (the sweep's folders under ``runs_dir``)."""
    common = [
        "data=embedded", f"data.dataset.root={data_dir}", f"data.dataset.max_samples={args.max_samples}",
        f"seed={args.seed}", "trainer.deterministic=true",
    ]  # fmt: skip
    # the variants train in parallel processes (joblib), one thread each: on 2 cores two single-thread fits
    # finish in about the time one two-thread fit takes; no loader workers (the jobs already share the cores)
    parallel = ["+launcher=joblib", f"hydra.launcher.n_jobs={args.workers}", "data.num_workers=0",
                "trainer.enable_progress_bar=false"] if args.workers > 1 else ["trainer.enable_progress_bar=true"]  # fmt: skip
    return ["fit", "-m", f"experiment={','.join(VARIANTS)}", *common, *fit_recipe(args.epochs), *parallel,
            f"hydra.sweep.dir={runs_dir}", "resume=false"]  # fmt: skip


def closed_loop_tasks(
    routes: list, taus: list[float], ckpt_of: Callable[[str], Path], loop_dir: Path
) -> list[dict[str, Any]]:
    """The expert, the zero policy, every variant and GEMINUS at each extra tau, each over all ``routes``
    in lock-step batches of ``DRIVE_BATCH``; one results file per model in ``loop_dir``."""
    tasks = [{"label": "expert", "kind": "expert"}, {"label": "zero_policy", "kind": "zero"}]
    tasks += [{"label": v, "kind": "planner", "ckpt": str(ckpt_of(v))} for v in VARIANTS]
    tasks += [
        {"label": f"geminus_tau{tau}", "kind": "planner", "tau": tau, "ckpt": str(ckpt_of("geminus"))}
        for tau in taus
    ]  # fmt: skip
    route_dicts = stages.route_dicts(routes)
    for task in tasks:
        task.update(key=task["label"], routes=route_dicts, batch=DRIVE_BATCH)
        task["out_json"] = str(loop_dir / f"{task['label']}.json")
    return tasks


def _qualitative(ckpt: Path, routes: list, out_dir: Path) -> list:
    """One frame per ability with every expert's trajectory drawn (GEMINUS, tau = 0.5)."""
    from tqdm import tqdm

    from moedrive.evaluation.figures import draw_trajectories
    from moedrive.sim.camera import CameraConfig
    from moedrive.sim.closed_loop import EpisodeConfig, run_route
    from moedrive.sim.policies import PlannerPolicy
    from moedrive.subsets import SUBSET_TITLES, embedded_subset

    policy = PlannerPolicy.from_checkpoint(str(ckpt))
    policy.all_experts = True
    camera = CameraConfig()
    panels, done = [], set()
    short = EpisodeConfig(time_limit_s=6.0)  # a frame from the first seconds of each route is enough
    for spec in tqdm(routes, desc="qualitative frames", unit="route"):
        subset = embedded_subset(spec.sim_type)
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

    from moedrive.evaluation.figures import plot_ds_vs_tau, plot_utilization_per_ability, qualitative_grid
    from moedrive.evaluation.report import build_report, tau_points, write_report
    from moedrive.evaluation.utilization import closed_loop_utilization
    from moedrive.sim.closed_loop import EpisodeConfig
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
    summary = stages.record(
        PROG, data_dir, args.routes_per_type, seed=args.seed, val_routes_per_type=args.val_routes_per_type,
        workers=args.workers,
    )  # fmt: skip
    timings["record + index"] = time.perf_counter() - t

    # 2. train the four ablations in one multirun ------------------------------------------------------------
    t = time.perf_counter()
    threads = max(1, (os.cpu_count() or 1) // args.workers) if args.workers > 1 else None
    stages.step(PROG, *fit_args(data_dir, runs_dir, args), threads=threads)
    timings["train 4 variants"] = time.perf_counter() - t

    def ckpt_of(variant: str) -> Path:  # one folder per sweep job, named by the swept key
        return runs_dir / f"experiment={variant}" / "checkpoints" / "last.ckpt"

    # 3. open loop -------------------------------------------------------------------------------------------
    t = time.perf_counter()
    open_loop = stages.open_loop(PROG, {v: ckpt_of(v) for v in VARIANTS}, test_dir)
    timings["open-loop test"] = time.perf_counter() - t

    # 4. closed loop -----------------------------------------------------------------------------------------
    t = time.perf_counter()
    routes = suite(args.eval_routes_per_type, base_seed=args.seed, first_index=1000)
    taus = [float(x) for x in args.taus.split(",") if x.strip()]
    results = stages.drive(closed_loop_tasks(routes, taus, ckpt_of, loop_dir), args.workers, reuse=False)
    timings["closed loop"] = time.perf_counter() - t

    # 5. figures and report ----------------------------------------------------------------------------------
    t = time.perf_counter()
    utilization = closed_loop_utilization(results["geminus"]["_checkpoint"]["records"])
    meta = {
        "seed": args.seed,
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}",
        "train_clips": summary["train_clips"],
        "val_clips": summary["val_clips"],
        "expert_failures_while_recording": len(summary["expert_failures"]),
        "epochs": args.epochs,
        "eval_routes": len(routes),
        "eval_routes_per_type": args.eval_routes_per_type,
        "wall_minutes": 0.0,
        "timings": timings,
        "gif": "route.gif",
    }
    report = build_report(
        scores={label: data["b2d_scores"] for label, data in results.items()},
        order=["expert", "zero_policy", *VARIANTS],
        open_loop=open_loop,
        default_tau=DEFAULT_TAU,
        taus=taus,
        utilization=utilization,
        meta=meta,
    )
    plot_ds_vs_tau(tau_points(report), out / "ds_vs_tau.png")
    geminus_experts = list(open_loop["geminus"]["expert_utilization"])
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
    report["meta"]["wall_minutes"] = (time.perf_counter() - start) / 60
    path = write_report(out, report, open_loop["geminus"])
    print(f"\n[moedrive] demo report: {path}  ({report['meta']['wall_minutes']:.1f} min)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""``moedrive study`` (``make study``): seeds x variants, driven closed loop on the same held-out routes, with intervals.

1. record expert demonstrations in the embedded simulator (resumes: complete clips are kept);
2. train every variant with every seed in ONE Hydra multirun
   (``moedrive fit -m experiment=a,b,... seed=0,1,2 data=embedded ... hydra.sweep.dir=<out>/runs``);
   a run folder that already holds the finished run with the same settings is reused (no multirun at all when
   every one does; otherwise the run-folder rules resume equal configs);
3. drive every trained model, GEMINUS also at several thresholds tau, the privileged expert and a zero policy
   over the same held-out routes (``suite(first_index=...)``, disjoint from the recorded ones), in parallel
   processes; one results file per (model, scenario type), reused when it is complete for the same checkpoint;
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

from moedrive.study.stats import model_label

PAPER_VARIANTS = ("single_expert", "vanilla_moe", "scenario_moe", "geminus")
OPTIONAL_VARIANTS = ("geminus_lora",)
LAUNCHERS = ("basic", "joblib", "slurm")
HELD_OUT_FIRST_INDEX = 2000
"""Study routes start at index 2000 of each type: recording uses 0.., ``moedrive drive`` 500.., the demo 1000.."""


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
    parser.add_argument("--routes-per-type", type=int, default=10, help="held-out routes per scenario type")
    parser.add_argument("--first-index", type=int, default=HELD_OUT_FIRST_INDEX, help="held-out route index")
    parser.add_argument("--epochs", type=int, default=5)
    parser.add_argument("--train-routes-per-type", type=int, default=6, help="recorded expert clips per type")
    parser.add_argument("--val-routes-per-type", type=int, default=1)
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
        "--launcher", choices=LAUNCHERS, default="joblib", help="Hydra launcher of the fits (default joblib)"
    )
    parser.add_argument(
        "--workers", type=int, default=2, help="parallel processes (recording, fits, driving)"
    )
    parser.add_argument("--no-references", action="store_true", help="skip the expert / zero-policy rows")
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
    except ValueError as exc:
        parser.error(str(exc))
    known = _known_experiments()
    for v in args.variant_list:
        if v not in known:
            parser.error(f"--variants: unknown experiment {v!r}; known: {', '.join(sorted(known))}")
    if args.tau_seeds < 0:
        parser.error(f"--tau-seeds must be >= 0, got {args.tau_seeds}")
    args.tau_seed_list = list(args.seed_list[: args.tau_seeds] if args.tau_seeds else args.seed_list)
    if not args.seed_list or not args.variant_list:
        parser.error("--seeds and --variants need at least one value each")
    if args.taus.strip() and "geminus" not in args.variant_list:
        parser.error("--taus needs geminus among --variants (pass --taus '' otherwise)")
    for tau in args.tau_list:
        if not tau >= 0.0:
            parser.error(f"--taus: {tau} must be >= 0")
    for key in ("routes_per_type", "epochs", "train_routes_per_type", "max_samples", "workers", "bins"):
        if getattr(args, key) < 1:
            parser.error(f"--{key.replace('_', '-')} must be >= 1, got {getattr(args, key)}")
    if args.first_index < args.train_routes_per_type * 2 + args.val_routes_per_type * 2:
        parser.error(
            "--first-index overlaps the recorded routes (recording may use indices up to 2 x per type)"
        )
    return args


def _known_experiments() -> set[str]:
    import moedrive.conf as conf

    folder = Path(conf.__file__).parent / "experiment"
    return {p.stem for p in folder.glob("*.yaml")}


def _moedrive(*verb_args: str) -> None:
    """Run a moedrive verb in a subprocess (the command a user would type); a failure ends the study."""
    import subprocess

    print(f"$ moedrive {' '.join(verb_args)}", flush=True)
    result = subprocess.run(
        [sys.executable, "-m", "moedrive.cli.main", *verb_args], env={**os.environ, "PYTHONUNBUFFERED": "1"}
    )
    if result.returncode != 0:
        raise SystemExit(
            f"moedrive study: error: moedrive {' '.join(verb_args)} failed (exit {result.returncode})"
        )


# -- training -------------------------------------------------------------------------------------------------
def fit_overrides(args: argparse.Namespace, data_dir: Path) -> list[str]:
    """The overrides every fit job shares (the sweep adds ``experiment=`` and ``seed=``)."""
    from moedrive.sim.recipe import fit_recipe

    return [
        "data=embedded",
        f"data.dataset.root={data_dir}",
        f"data.dataset.max_samples={args.max_samples}",
        *fit_recipe(args.epochs),  # the last epoch at a tenth of the learning rate
        # the study reads the final validation only: validating after every epoch cost ~15% of a fit
        f"++trainer.check_val_every_n_epoch={args.epochs}",
        "++trainer.num_sanity_val_steps=0",
        "trainer.deterministic=true",
        "trainer.enable_progress_bar=false",
        # no loader worker processes: the launcher's jobs already share the cores, and joblib's loky workers
        # cannot start a DataLoader worker (one value for every launcher, so a run resumes under any of them)
        "data.num_workers=0",
        *args.fit_override,
    ]


def find_runs(runs_dir: Path) -> dict[tuple[str, int], Path]:
    """(experiment, seed) -> run folder, for every folder under ``runs_dir`` holding a finished fit."""
    import yaml

    found: dict[tuple[str, int], Path] = {}
    for metrics_file in sorted(runs_dir.glob("*/metrics.json")):
        folder = metrics_file.parent
        try:
            metrics = json.loads(metrics_file.read_text())
            config = yaml.safe_load((folder / "config.yaml").read_text())
        except (OSError, ValueError, yaml.YAMLError):
            continue
        if not (folder / "checkpoints" / "last.ckpt").exists() or metrics.get("command") != "fit":
            continue
        found[(str(metrics.get("experiment")), int(config.get("seed", -1)))] = folder
    return found


_NEUTRAL = ("experiment", "seed", "launcher", "trainer.max_epochs", "trainer.enable_progress_bar")


def _same_overrides(recorded: dict[str, Any], wanted: list[str]) -> bool:
    """The run was trained with exactly the study's fit overrides (other than the swept and neutral keys)."""

    def norm(items: dict[str, Any]) -> dict[str, str]:
        return {
            k.lstrip("+"): str(v).lower()
            for k, v in items.items()
            if k.lstrip("+") not in _NEUTRAL and not k.lstrip("+").startswith("hydra.")
        }

    return norm(recorded) == norm(dict(o.split("=", 1) for o in wanted))


def run_is_complete(folder: Path, args: argparse.Namespace, data_dir: Path) -> bool:
    """A finished fit of this study's settings: every epoch done, same data and sample cap."""
    import yaml

    try:
        metrics = json.loads((folder / "metrics.json").read_text())
        config = yaml.safe_load((folder / "config.yaml").read_text())
    except (OSError, ValueError, yaml.YAMLError):
        return False
    dataset = (config.get("data") or {}).get("dataset") or {}
    if not _same_overrides(metrics.get("overrides") or {}, fit_overrides(args, data_dir)):
        return False
    return (
        int(metrics.get("epoch", -1)) + 1 >= args.epochs
        and int((config.get("trainer") or {}).get("max_epochs", -1)) == args.epochs
        and Path(str(dataset.get("root"))).resolve() == data_dir.resolve()
        and dataset.get("max_samples") == args.max_samples
    )


def _finished_since(runs_dir: Path, wanted, missing, args, data_dir: Path) -> int:
    found = find_runs(runs_dir) if runs_dir.exists() else {}
    return sum(1 for key in missing if key in found and run_is_complete(found[key], args, data_dir))


def run_watched(verb_args: list[str], log: Path, count_done, total: int, poll_s: float = 5.0) -> None:
    """Run ``moedrive <verb_args>`` in a subprocess, its output to ``log``, with a progress bar over finished
    runs (``count_done()``) and the time left; a failure ends the study with the log's last lines."""
    import subprocess

    from tqdm import tqdm

    log.parent.mkdir(parents=True, exist_ok=True)
    print(f"$ moedrive {' '.join(verb_args)}\n  (output: {log})", flush=True)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    with open(log, "ab") as handle, tqdm(total=total, desc="train", unit="run", smoothing=0) as bar:
        proc = subprocess.Popen(
            [sys.executable, "-m", "moedrive.cli.main", *verb_args],
            stdout=handle,
            stderr=subprocess.STDOUT,
            env=env,
        )
        try:
            while proc.poll() is None:
                time.sleep(poll_s)
                bar.update(max(0, count_done() - bar.n))
        except BaseException:
            proc.terminate()
            proc.wait()
            raise
        bar.update(max(0, count_done() - bar.n))
    if proc.returncode != 0:
        tail = log.read_text(errors="replace").splitlines()[-15:]
        print("\n".join(tail), file=sys.stderr)
        raise SystemExit(
            f"moedrive study: error: moedrive {verb_args[0]} failed (exit {proc.returncode}); log: {log}"
        )


def fit_threads(args: argparse.Namespace) -> int:
    """Torch threads of each fit, under every launcher: ``OMP_NUM_THREADS`` when it is set (e.g. a SLURM
    node's ``cpus_per_task``), else this machine's share of the cores for ``--workers`` jobs at a time."""
    value = os.environ.get("OMP_NUM_THREADS", "").strip()
    if value:
        if not value.isdigit() or int(value) < 1:
            raise _fail(f"OMP_NUM_THREADS={value!r}: expected a positive integer (torch threads of each fit)")
        return int(value)
    return max(1, (os.cpu_count() or 1) // args.workers)


def train(args: argparse.Namespace, data_dir: Path, runs_dir: Path) -> dict[tuple[str, int], Path]:
    """One Hydra multirun over variants x seeds (skipped when every run is already complete)."""
    wanted = [(v, s) for v in args.variant_list for s in args.seed_list]
    found = find_runs(runs_dir) if runs_dir.exists() else {}
    missing = [key for key in wanted if key not in found or not run_is_complete(found[key], args, data_dir)]
    if not missing:
        print(f"[study] all {len(wanted)} trained runs are complete in {runs_dir}: reused", flush=True)
        return {key: found[key] for key in wanted}
    print(
        f"[study] training {len(missing)} of {len(wanted)} runs (the rest resume or are reused)", flush=True
    )
    launcher: list[str] = []
    if args.launcher == "joblib":
        launcher = ["+launcher=joblib", f"hydra.launcher.n_jobs={args.workers}"]
    elif args.launcher == "slurm":
        launcher = ["+launcher=slurm"]
    # every launcher trains with the same torch threads per fit (sbatch passes the environment on): a fit's
    # figures depend on its intra-op thread count, so the launcher alone must not change the report
    previous_threads = os.environ.get("OMP_NUM_THREADS")
    os.environ["OMP_NUM_THREADS"] = str(fit_threads(args))
    try:
        run_watched(
            [
                "fit", "-m", f"experiment={','.join(args.variant_list)}", f"seed={','.join(map(str, args.seed_list))}",
                *fit_overrides(args, data_dir), f"hydra.sweep.dir={runs_dir}", *launcher,
            ],
            log=runs_dir / "fit.log",
            count_done=lambda: _finished_since(runs_dir, wanted, missing, args, data_dir),
            total=len(missing),
        )  # fmt: skip
    finally:
        if previous_threads is None:
            os.environ.pop("OMP_NUM_THREADS", None)
        else:
            os.environ["OMP_NUM_THREADS"] = previous_threads
    found = find_runs(runs_dir)
    bad = [key for key in wanted if key not in found or not run_is_complete(found[key], args, data_dir)]
    if bad:
        names = ", ".join(f"{v} seed {s}" for v, s in bad)
        raise SystemExit(
            f"moedrive study: error: the multirun left no finished run for: {names} (in {runs_dir})"
        )
    return {key: found[key] for key in wanted}


# -- closed loop ----------------------------------------------------------------------------------------------
def _fingerprint(task: dict[str, Any]) -> dict[str, Any]:
    """What a results file must have been driven with to be reused (the checkpoint file, tau, the routes)."""
    fp: dict[str, Any] = {
        "kind": task["kind"],
        "tau": task.get("tau"),
        "routes": [r["route_id"] for r in task["routes"]],
        "route_seeds": [r["seed"] for r in task["routes"]],  # --data-seed moves the seeds, not the ids
        "batch": task.get("batch", 1),  # lock-step batches change the network's float rounding
    }
    if task.get("ckpt"):
        stat = Path(task["ckpt"]).stat()
        fp.update(ckpt=str(task["ckpt"]), ckpt_size=stat.st_size, ckpt_mtime_ns=stat.st_mtime_ns)
    return fp


def reusable(path: Path, fingerprint: dict[str, Any]) -> dict[str, Any] | None:
    """The results file at ``path`` when it is complete and was driven as ``fingerprint`` says, else ``None``."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    checkpoint = data.get("_checkpoint") or {}
    records = checkpoint.get("records") or []
    n = len(fingerprint["routes"])
    if data.get("study") != fingerprint or checkpoint.get("progress") != [n, n] or len(records) != n:
        return None
    ids = [r.get("route_id") for r in records]
    if ids != [f"RouteScenario_{i}_rep0" for i in fingerprint["routes"]]:
        return None
    return data


def drive_task(task: dict[str, Any]) -> dict[str, Any]:
    """One (model, route chunk) closed-loop evaluation in a worker process; writes its results file."""
    import torch

    torch.set_num_threads(1)
    from moedrive.runs import write_json
    from moedrive.sim.closed_loop import evaluate_suite
    from moedrive.sim.policies import policy_factory
    from moedrive.sim.scenarios import RouteSpec

    routes = [RouteSpec(**r) for r in task["routes"]]
    factory = policy_factory(task["kind"], task.get("ckpt"), task.get("tau"))
    start = time.perf_counter()
    data = evaluate_suite(factory, routes, progress=False, batch=task.get("batch", 1))
    data["study"] = task["fingerprint"]
    data["study_wall_s"] = time.perf_counter() - start
    write_json(task["out_json"], data)
    return {"key": task["key"], "data": data}


def drive(tasks: list[dict[str, Any]], workers: int) -> dict[tuple[str, str], dict[str, Any]]:
    """Run (or reuse) every chunk; a progress bar over routes with the time left."""
    from tqdm import tqdm

    from moedrive.sim.pool import imap_spawned

    results: dict[tuple[str, str], dict[str, Any]] = {}
    todo = []
    for task in tasks:
        task["fingerprint"] = _fingerprint(task)
        data = reusable(Path(task["out_json"]), task["fingerprint"])
        if data is None:
            todo.append(task)
        else:
            results[task["key"]] = data
    total = sum(len(t["routes"]) for t in tasks)
    done = total - sum(len(t["routes"]) for t in todo)
    print(f"[study] closed loop: {len(tasks)} chunks, {len(tasks) - len(todo)} reused", flush=True)
    bar = tqdm(total=total, initial=done, desc="closed loop", unit="route", smoothing=0)
    try:
        if todo:
            for out in imap_spawned(drive_task, todo, min(workers, len(todo))):  # always ends its workers
                results[out["key"]] = out["data"]
                bar.update(len(out["data"]["_checkpoint"]["records"]))
    finally:
        bar.close()
    return results


def closed_loop_tasks(
    args: argparse.Namespace,
    runs: dict[tuple[str, int], Path],
    loop_dir: Path,
    taus_default: dict[int, float],
) -> tuple[list[dict[str, Any]], list, list[str]]:
    """(chunk tasks, routes, model labels): one chunk per (model, scenario type)."""
    from moedrive.sim.scenarios import suite

    routes = suite(args.routes_per_type, base_seed=args.data_seed, first_index=args.first_index)
    by_type: dict[str, list[dict[str, Any]]] = {}
    for r in routes:
        by_type.setdefault(r.sim_type, []).append(
            {"sim_type": r.sim_type, "seed": r.seed, "route_id": r.route_id}
        )
    models: list[dict[str, Any]] = []
    if not args.no_references:
        models += [{"label": "expert", "kind": "expert"}, {"label": "zero_policy", "kind": "zero"}]
    for (variant, seed), folder in runs.items():
        ckpt = str(folder / "checkpoints" / "last.ckpt")
        models.append({"label": model_label(variant, seed), "kind": "planner", "ckpt": ckpt})
        if variant == "geminus" and seed in args.tau_seed_list:
            for tau in args.tau_list:
                if math.isclose(tau, taus_default.get(seed, float("nan"))):
                    continue  # the default-tau run above is that point
                models.append(
                    {"label": model_label(variant, seed, tau), "kind": "planner", "ckpt": ckpt, "tau": tau}
                )
    tasks = []
    for model in models:
        for sim_type, chunk in by_type.items():
            tasks.append(
                {
                    **model,
                    "key": (model["label"], sim_type),
                    "routes": chunk,
                    "out_json": str(loop_dir / model["label"] / f"{sim_type}.json"),
                    # lock-step batches for the planners (the reference policies drive route by route)
                    "batch": args.drive_batch if model["kind"] == "planner" else 1,
                }
            )
    return tasks, routes, [m["label"] for m in models]


def merged_records(results: dict[tuple[str, str], dict[str, Any]], label: str, routes: list) -> list[dict]:
    """One model's records in the suite's route order (the chunks put back together)."""
    by_id = {}
    for (lab, _), data in results.items():
        if lab == label:
            for record in data["_checkpoint"]["records"]:
                by_id[record["route_id"]] = record
    return [by_id[f"RouteScenario_{r.route_id}_rep0"] for r in routes]


# CPU-seconds measured on this project's 2-core x86_64 machines (docs/study.md, "Cost and defaults")
FIT_STARTUP_CPU_S = 9.0
# per sample and epoch: the default study's 20 fits took 1072 s wall, two one-thread jobs at a time (~107 CPU-s
# a fit: 5 x 3000 training samples + one validation pass over ~1700 frames)
FIT_CPU_S_PER_SAMPLE_EPOCH = 0.0059
ROUTE_CPU_S = {"planner": 0.7, "expert": 0.6, "zero": 0.2}  # planner: lock-step batches of 10 (docs/study.md)
VAL_FRAMES_PER_CLIP = 170


def estimate_minutes(args: argparse.Namespace) -> dict[str, float]:
    """Rough wall minutes per stage on an idle machine with ``os.cpu_count()`` cores (the unit costs above)."""
    cores = max(1, min(os.cpu_count() or 1, args.workers))
    n_runs = len(args.variant_list) * len(args.seed_list)
    val = min(args.max_samples, 10 * args.val_routes_per_type * VAL_FRAMES_PER_CLIP)
    fit = FIT_STARTUP_CPU_S + (args.epochs * args.max_samples + val) * FIT_CPU_S_PER_SAMPLE_EPOCH  # val: once
    routes = 10 * args.routes_per_type
    n_tau = len(args.tau_list) * len(args.tau_seed_list) if "geminus" in args.variant_list else 0
    drive_cpu = routes * ((n_runs + n_tau) * ROUTE_CPU_S["planner"])
    if not args.no_references:
        drive_cpu += routes * (ROUTE_CPU_S["expert"] + ROUTE_CPU_S["zero"])
    return {"train": n_runs * fit / cores / 60, "closed loop": drive_cpu / cores / 60}


def _fail(message: str) -> SystemExit:
    """A one-line usage error (exit status 2, as argparse's)."""
    print(f"moedrive study: error: {message}", file=sys.stderr)
    return SystemExit(2)


def plan_components(plan_from: str | None) -> tuple[dict[str, float], str]:
    """The DS variance components a plan uses: a previous study's ``report.json``, else the defaults."""
    from moedrive.study.stats import DEFAULT_COMPONENTS

    if plan_from is None:
        return dict(DEFAULT_COMPONENTS), "defaults (the first default study's split, docs/study.md)"
    path = Path(plan_from) / "report.json"
    try:
        report = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise _fail(f"--plan-from {plan_from}: cannot read {path} ({exc})") from None
    comps = (report.get("components") or {}).get("driving_score")
    keys = ("model", "route_x_variant", "residual")
    if not isinstance(comps, dict) or any(not isinstance(comps.get(k), (int, float)) for k in keys):
        raise _fail(
            f"--plan-from {plan_from}: {path} has no components.driving_score with {', '.join(keys)} "
            "(written by a study before issue 17?)"
        )
    return {k: float(v) for k, v in comps.items()}, str(path)


def plan(args: argparse.Namespace) -> dict[str, Any]:
    """The power of the planned design (seeds x routes) from the components, and the time estimate."""
    from moedrive.study.stats import power_analysis

    comps, source = plan_components(args.plan_from)
    n_seeds, routes = len(args.seed_list), 10 * args.routes_per_type
    if n_seeds < 2:
        raise _fail("--plan needs 2+ --seeds (one seed has no seed variance)")
    power = power_analysis(comps, n_seeds, routes, 10 if args.routes_per_type > 1 else 1,
                           n_var=max(2, len(args.variant_list)))  # fmt: skip
    return {"components": comps, "source": source, "power": power, "estimate_min": estimate_minutes(args)}


def print_plan(p: dict[str, Any]) -> None:
    from moedrive.study.report import power_text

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


# -- main -----------------------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.plan:
        print_plan(plan(args))
        return 0
    os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
    from moedrive.sim.recorder import record_dataset
    from moedrive.study import report as study_report
    from moedrive.study.uncertainty import reliability

    out = Path(args.out).resolve()
    data_dir, runs_dir, loop_dir = out / "data", out / "runs", out / "closed_loop"
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    start = time.perf_counter()
    n_runs = len(args.variant_list) * len(args.seed_list)
    print(
        f"[study] {len(args.variant_list)} variants x {len(args.seed_list)} seeds = {n_runs} trained models, "
        f"{10 * args.routes_per_type} held-out routes, taus {args.tau_list or '-'}; output {out}",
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
    summary = record_dataset(
        data_dir, args.train_routes_per_type, seed=args.data_seed, val_routes_per_type=args.val_routes_per_type,
        workers=args.workers,
    )  # fmt: skip
    _moedrive(
        "data", "index", str(data_dir), "--val-clips", str(data_dir / "val_clips.txt"), "--scenario-table",
        "embedded", "--no-teacher", "--cache", "--image-size", "64", "128",
    )  # fmt: skip
    timings["record + index"] = time.perf_counter() - t

    # 2. train ------------------------------------------------------------------------------------------------
    t = time.perf_counter()
    runs = train(args, data_dir, runs_dir)
    timings["train"] = time.perf_counter() - t
    open_loop = {key: json.loads((folder / "metrics.json").read_text()) for key, folder in runs.items()}
    taus_default = {
        s: float(m.get("tau"))
        for (v, s), m in open_loop.items()
        if v == "geminus" and m.get("tau") is not None
    }

    # 3. closed loop ------------------------------------------------------------------------------------------
    t = time.perf_counter()
    tasks, routes, labels = closed_loop_tasks(args, runs, loop_dir, taus_default)
    results = drive(tasks, args.workers)
    records = {label: merged_records(results, label, routes) for label in labels}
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
        "epochs": args.epochs,
        "max_samples": args.max_samples,
        "train_routes_per_type": args.train_routes_per_type,
        "val_routes_per_type": args.val_routes_per_type,
        "train_clips": summary.get("train_clips"),
        "val_clips": summary.get("val_clips"),
        "taus": args.tau_list,
        "tau_seeds": args.tau_seed_list,
        "default_tau": sorted(set(taus_default.values())),
        "launcher": args.launcher,
        "workers": args.workers,
        "fit_threads": fit_threads(args),
        "fit_overrides": fit_overrides(args, data_dir),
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
    )
    timings["statistics"] = time.perf_counter() - t
    report["settings"]["timings_s"] = {**timings, "total": time.perf_counter() - start}
    path = study_report.write(out, report)
    print(f"\n[moedrive] study report: {path}  ({(time.perf_counter() - start) / 60:.1f} min)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

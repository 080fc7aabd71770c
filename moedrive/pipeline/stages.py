"""The stages of an experiment in the embedded simulator, run by ``moedrive demo`` and ``moedrive study`` alike.

1. :func:`record`: expert demonstrations in the Bench2Drive clip format, then ``moedrive data index``;
2. :func:`step` / :func:`step_watched`: the training multirun (``moedrive fit -m ...``, the recipe of
   :mod:`moedrive.pipeline.recipe`), and any other verb, in a subprocess as a user would type it;
3. :func:`open_loop`: ``moedrive test`` of each checkpoint with its own saved config;
4. :func:`drive`: closed-loop tasks (one model over a list of routes each) in spawned processes
   (:mod:`moedrive.pipeline.pool`), a model's small tasks packed into one lock-step batch (:func:`pack`), a
   results file per task, reused when complete for the same settings (:func:`fingerprint`, :func:`reusable`);
5. the report: each preset formats its own (``moedrive.evaluation.report`` for the demo,
   ``moedrive.study.report`` for the study) from the shared tables and figures of ``moedrive.evaluation``.

Each preset decides the arguments (how many routes, which overrides, which tasks); the stages do the work the
same way for both.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from moedrive.pipeline import runner


def step(prog: str, *args: str, threads: int | None = None) -> None:
    """Run ``moedrive <args>`` (its output on this terminal); a failure ends ``prog`` with one line."""
    print(f"\n$ {runner.shown(*args, threads=threads)}", flush=True)
    result = runner.run(*args, threads=threads)
    if result.returncode != 0:
        raise SystemExit(f"{prog}: error: moedrive {' '.join(args)} failed (exit {result.returncode})")


def step_watched(
    prog: str, args: Sequence[str], log: Path, count_done: Callable[[], int], total: int, poll_s: float = 5.0
) -> None:
    """Run ``moedrive <args>`` with its output to ``log`` and a progress bar over finished units
    (``count_done()``) with the time left; a failure ends ``prog`` with the log's last lines."""
    import subprocess

    from tqdm import tqdm

    log.parent.mkdir(parents=True, exist_ok=True)
    print(f"$ {runner.shown(*args)}\n  (output: {log})", flush=True)
    with open(log, "ab") as handle, tqdm(total=total, desc="train", unit="run", smoothing=0) as bar:
        proc = runner.start(*args, stdout=handle, stderr=subprocess.STDOUT)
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
        raise SystemExit(f"{prog}: error: moedrive {args[0]} failed (exit {proc.returncode}); log: {log}")


# -- 1. record and index ------------------------------------------------------------------------------------------
INDEX_ARGS = ("--scenario-table", "embedded", "--no-teacher", "--cache", "--image-size", "64", "128")
"""``moedrive data index`` options of the embedded clips (no teacher features, cached 64 x 128 images)."""


def record(
    prog: str, data_dir: Path, routes_per_type: int, *, seed: int, val_routes_per_type: int, workers: int
) -> dict[str, Any]:
    """Record the expert's clips into ``data_dir`` (resumes: complete clips are kept), then index them;
    returns the recorder's summary (``train_clips``, ``val_clips``, ``expert_failures``)."""
    from moedrive.sim.recorder import record_dataset

    summary = record_dataset(
        data_dir, routes_per_type, seed=seed, val_routes_per_type=val_routes_per_type, workers=workers
    )
    step(prog, "data", "index", str(data_dir), "--val-clips", str(data_dir / "val_clips.txt"), *INDEX_ARGS)
    return summary


# -- 3. open loop -------------------------------------------------------------------------------------------------
def open_loop(prog: str, checkpoints: Mapping[str, Path], test_dir: Path) -> dict[str, dict[str, Any]]:
    """``moedrive test`` of each checkpoint (with its own saved config) into ``test_dir/<name>``; its metrics."""
    from moedrive.run_folder import metrics_path

    metrics = {}
    for name, ckpt in checkpoints.items():
        step(
            prog,
            "test",
            "trainer.enable_progress_bar=false",
            f"ckpt_path={ckpt}",
            f"hydra.run.dir={test_dir / name}",
        )
        metrics[name] = json.loads(metrics_path(test_dir / name, "test").read_text())
    return metrics


# -- 4. closed loop -----------------------------------------------------------------------------------------------
def fingerprint(task: Mapping[str, Any]) -> dict[str, Any]:
    """What a results file must have been driven with to be reused (the checkpoint file, tau, the routes)."""
    fp: dict[str, Any] = {
        "kind": task["kind"],
        "tau": task.get("tau"),
        "routes": [r["route_id"] for r in task["routes"]],
        "route_seeds": [r["seed"] for r in task["routes"]],  # another data seed moves the seeds, not the ids
        "batch": task.get("batch", 1),  # lock-step batches change the network's float rounding
    }
    if task.get("force_expert"):
        fp["force_expert"] = task["force_expert"]
    if task.get("runtime"):
        fp["runtime"] = dict(task["runtime"])  # another memory layout, other float rounding
    if task.get("ckpt"):
        size, mtime_ns = checkpoint_stamp(task["ckpt"])
        fp.update(ckpt=str(task["ckpt"]), ckpt_size=size, ckpt_mtime_ns=mtime_ns)
    return fp


def checkpoint_stamp(ckpt: str | Path) -> tuple[int, int]:
    """``(size, mtime_ns)`` of a checkpoint file: with its path, which file a results file or a kept planner
    was built from (a retrained checkpoint at the same path differs)."""
    stat = Path(ckpt).stat()
    return stat.st_size, stat.st_mtime_ns


def reusable(path: Path, fingerprint: Mapping[str, Any]) -> dict[str, Any] | None:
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


def drive_task(job: Mapping[str, Any]) -> list[dict[str, Any]]:
    """One closed-loop job in a worker process: its tasks (``job["parts"]``, all the same model: ``kind``
    ``planner`` with ``ckpt`` and ``tau`` or ``force_expert``, ``expert``, ``zero``) over their routes, ``batch`` routes in
    lock-step; writes each task's leaderboard-format results to its ``out_json`` (with its fingerprint when it
    has one). Returns ``[{"key", "data"}]``, one per task."""
    import torch

    torch.set_num_threads(1)
    from moedrive.runs import write_json
    from moedrive.sim.closed_loop import evaluate_suite, results_file
    from moedrive.sim.policies import policy_factory
    from moedrive.sim.scenarios import RouteSpec

    parts = job["parts"]
    first = parts[0]
    routes = [RouteSpec(**r) for part in parts for r in part["routes"]]
    factory = policy_factory(
        first["kind"],
        first.get("ckpt"),
        first.get("tau"),
        force_expert=first.get("force_expert"),
        runtime=first.get("runtime"),
    )
    start = time.perf_counter()
    driven = evaluate_suite(
        _kept(first, factory, policy_factory), routes, progress=False, batch=first.get("batch", 1)
    )
    records = driven["_checkpoint"]["records"]
    wall = time.perf_counter() - start
    out, at = [], 0
    for part in parts:
        n = len(part["routes"])
        own = records[at : at + n]
        at += n
        own = [{**record, "index": i} for i, record in enumerate(own)]  # the indices of its own routes
        data = results_file(own, n)
        if "fingerprint" in part:
            data["study"] = part["fingerprint"]
            data["study_wall_s"] = wall * n / len(routes)  # the job's time, shared by its routes
        write_json(part["out_json"], data)
        out.append({"key": part["key"], "data": data})
    return out


_KEPT: dict[str, Any] = {}
"""The last planner this worker process loaded (``key``, ``policy``): :func:`pack` orders a study's jobs by
model, so consecutive jobs of a worker are mostly one model's, and loading its checkpoint again (~0.6 s, a
closed loop of 300+ jobs) is saved."""


def _kept(task: Mapping[str, Any], factory: Any, maker: Any) -> Any:
    """``factory`` for ``task``'s model, or one returning the planner the previous job of this worker loaded for
    the same model (the same checkpoint file, size and mtime; tau; forced expert; runtime). A planner policy
    is stateless between routes (``reset()`` per route, as within a job), so its routes drive as with a fresh
    one; the reference policies are built each time (they cost nothing to build). ``maker`` (the factory's
    maker, :func:`moedrive.sim.policies.policy_factory`) is part of the key: a substituted one builds anew."""
    if task["kind"] != "planner" or not task.get("ckpt"):
        return factory
    key = (*_model(task), *checkpoint_stamp(task["ckpt"]), id(maker))
    if _KEPT.get("key") != key:
        _KEPT.clear()  # one model at a time: a worker's memory holds one network
        _KEPT.update(key=key, policy=factory())
    policy = _KEPT["policy"]
    return lambda: policy


def _model(task: Mapping[str, Any]) -> tuple:
    """What builds a task's policy: kind, checkpoint, tau, forced expert, runtime options."""
    runtime = tuple(sorted((task.get("runtime") or {}).items()))
    return (task["kind"], task.get("ckpt"), task.get("tau"), task.get("force_expert"), runtime)


def _same_model(task: Mapping[str, Any]) -> tuple:
    """Tasks that may share a lock-step job: the same policy (:func:`_model`) and batch."""
    return (*_model(task), task.get("batch", 1))


def pack(tasks: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Jobs of tasks: consecutive tasks of one model share a job while their routes fit one lock-step batch
    (a study with one route per scenario type drives a model's ten types in one batch of ten, not ten batches of
    one route and nine pads).

    A route's frames go through the network in a batch of the same shape whichever routes share it, but a
    dispatching model's experts see sub-batches whose sizes depend on them, which moves the float rounding: a
    job's routes are part of each of its tasks' fingerprints (:func:`drive`), and the jobs are packed from the
    whole task list, so a resumed run drives the same jobs as a fresh one."""
    jobs: list[dict[str, Any]] = []
    for task in tasks:
        last = jobs[-1]["parts"] if jobs else None
        batch = task.get("batch", 1)
        if (
            last
            and batch > 1
            and _same_model(last[-1]) == _same_model(task)
            and sum(len(t["routes"]) for t in last) + len(task["routes"]) <= batch
        ):
            last.append(task)
        else:
            jobs.append({"parts": [task]})
    return jobs


def drive(tasks: list[dict[str, Any]], workers: int, reuse: bool = True) -> dict[Any, dict[str, Any]]:
    """Run every task (``reuse``: or take its complete results file) in ``workers`` spawned processes, tasks
    of one model packed into lock-step batches (:func:`pack`); a progress bar over routes with the time left.
    Returns ``task["key"]`` -> its results."""
    from tqdm import tqdm

    from moedrive.pipeline.pool import imap_spawned

    results: dict[Any, dict[str, Any]] = {}
    jobs = []
    for job in pack(tasks):
        parts, found = job["parts"], []
        if reuse:
            together = [r["route_id"] for part in parts for r in part["routes"]] if len(parts) > 1 else None
            for part in parts:
                part["fingerprint"] = {**fingerprint(part), **({"job_routes": together} if together else {})}
                found.append(reusable(Path(part["out_json"]), part["fingerprint"]))
        if reuse and all(data is not None for data in found):
            results.update((part["key"], data) for part, data in zip(parts, found))
        else:
            jobs.append(job)  # a job is driven whole: its tasks' results depend on each other's routes
    total = sum(len(t["routes"]) for t in tasks)
    todo = [part for job in jobs for part in job["parts"]]
    done = total - sum(len(t["routes"]) for t in todo)
    print(
        f"[moedrive] closed loop: {len(tasks)} tasks, {len(tasks) - len(todo)} reused, "
        f"{len(todo)} to drive in {len(jobs)} jobs",
        flush=True,
    )
    bar = tqdm(total=total, initial=done, desc="closed loop", unit="route", smoothing=0)
    try:
        if jobs:
            for outs in imap_spawned(drive_task, jobs, min(workers, len(jobs))):  # always ends its workers
                for out in outs:
                    results[out["key"]] = out["data"]
                    bar.update(len(out["data"]["_checkpoint"]["records"]))
    finally:
        bar.close()
    return results


def route_dicts(routes: Sequence[Any]) -> list[dict[str, Any]]:
    """The picklable form of :class:`moedrive.sim.scenarios.RouteSpec` routes a task carries."""
    return [{"sim_type": r.sim_type, "seed": r.seed, "route_id": r.route_id} for r in routes]


def merged_records(results: Mapping[Any, Mapping[str, Any]], label: str, routes: Sequence[Any]) -> list[dict]:
    """One model's records in the routes' order, from the tasks keyed ``(label, chunk)`` that drove it."""
    by_id = {}
    for (lab, _), data in results.items():
        if lab == label:
            for record in data["_checkpoint"]["records"]:
                by_id[record["route_id"]] = record
    return [by_id[f"RouteScenario_{r.route_id}_rep0"] for r in routes]

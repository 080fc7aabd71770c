"""Record expert demonstrations as Bench2Drive clips, so the Bench2Drive reader trains on them unchanged.

One clip per successful route, named ``<SimType>_Town01_Route<id>_Weather0``::

    <clip>/anno/00000.json.gz          one gzipped JSON per 10 Hz frame
    <clip>/camera/rgb_front/00000.jpg  the top-down camera frame of the same step

Annotation keys (Bench2Drive's): ``x``, ``y`` (ego world position, m; highway-env's plane is used as-is, it is
left-handed like CARLA's), ``theta`` (compass heading = highway-env heading + pi/2, so the reader's
``phi = theta - pi/2`` transform yields (forward, right)), ``speed`` (m/s), ``x_target``/``y_target`` (the
route target point, world), ``next_command`` (CARLA RoadOption), ``only_ap_brake`` (false). Extra keys:
``throttle``/``steer``/``brake`` (the PID output applied), ``acceleration``/``steering`` (the physical command),
``light_state`` (-1 none ahead, 0 green, 1 yellow, 2 red), ``speed_limit`` (m/s), ``route_s``,
``route_completion``, ``sim_time``, ``expert``, ``reason``. No ``expert_assessment`` (there is no teacher).

Only routes the expert completes without any infraction are kept; the expert keeps driving ``post_goal_s``
after the goal so the last frames of the route still have 2 s of future waypoints. Same seed -> byte-identical
annotations (gzip with mtime 0, sorted keys, rounded floats) and identical JPEGs.
"""

from __future__ import annotations

import gzip
import io
import json
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

from moedrive.sim import scoring
from moedrive.sim.camera import CameraConfig
from moedrive.sim.closed_loop import EpisodeConfig, StepState, run_route
from moedrive.sim.conventions import compass_from_heading
from moedrive.sim.policies import ExpertPolicy
from moedrive.sim.scenarios import SCENARIO_TYPES, RouteSpec, suite

MIN_FRAMES = 45
"""The reader skips clips under 21 frames and samples frames i in [0, frames - 26); 45 leaves 20 samples."""
JPEG_QUALITY = 90
VAL_LIST = "val_clips.txt"
TRAIN_LIST = "train_clips.txt"
SUMMARY = "summary.json"


@dataclass
class RecorderConfig:
    camera: CameraConfig = field(default_factory=CameraConfig)
    jpeg_quality: int = JPEG_QUALITY
    post_goal_s: float = 2.5
    min_frames: int = MIN_FRAMES


def frame_annotation(env, state: StepState, control_mapping) -> dict:
    """The Bench2Drive annotation of one step (state *before* the step's action is applied)."""
    ego = env.vehicle
    acceleration, steering = control_mapping.physical(state.control)
    info = state.info
    return {
        "x": _round(ego.position[0]),
        "y": _round(ego.position[1]),
        "theta": _round(compass_from_heading(float(ego.heading))),
        "speed": _round(ego.speed),
        "x_target": _round(state.target_world[0]),
        "y_target": _round(state.target_world[1]),
        "next_command": int(state.observation.command),
        "only_ap_brake": False,
        "throttle": _round(state.control.throttle),
        "steer": _round(state.control.steer),
        "brake": _round(state.control.brake),
        "acceleration": _round(acceleration),
        "steering": _round(steering),
        "light_state": int(state.light_state),
        "speed_limit": _round(state.speed_limit),
        "route_s": _round(state.route_s),
        "route_completion": _round(env.route.completion(state.route_s)),
        "sim_time": _round(state.time),
        "expert": str(info.get("expert", "")),
        "reason": str(info.get("reason", "")),
    }


def _round(value, digits: int = 6) -> float:
    return round(float(value), digits)


def encode_annotation(annotation: dict) -> bytes:
    """Deterministic gzipped JSON (sorted keys, no timestamp in the gzip header)."""
    return gzip.compress(json.dumps(annotation, sort_keys=True).encode("utf-8"), compresslevel=6, mtime=0)


def encode_jpeg(image: np.ndarray, quality: int) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="JPEG", quality=quality)
    return buffer.getvalue()


class _ClipCollector:
    """``on_step`` callback buffering a clip's frames in memory (written only if the route succeeds)."""

    def __init__(self, config: RecorderConfig, control_mapping) -> None:
        self.config = config
        self.control_mapping = control_mapping
        self.annotations: list[bytes] = []
        self.images: list[bytes] = []

    def __call__(self, env, state: StepState) -> None:
        if state.observation.image is None:
            raise RuntimeError("the recorder needs the camera image in every observation")
        self.annotations.append(encode_annotation(frame_annotation(env, state, self.control_mapping)))
        self.images.append(encode_jpeg(state.observation.image, self.config.jpeg_quality))


def record_route(spec: RouteSpec, out_dir: str | Path, config: RecorderConfig | None = None) -> dict:
    """Drive the expert over ``spec`` and write its clip under ``out_dir`` if the route succeeds.

    Returns ``{"clip", "kept", "frames", "status", "reason", "record"}``.
    """
    config = config or RecorderConfig()
    episode = EpisodeConfig(camera=config.camera, post_goal_s=config.post_goal_s, render=True)
    collector = _ClipCollector(config, episode.control)
    record = run_route(spec, ExpertPolicy(), config=episode, on_step=collector)
    frames = len(collector.annotations)
    reason = None
    if not scoring.is_success(record):
        reason = f"expert failed: {record['status']} ({record['meta']['termination']})"
    elif record["meta"].get("post_goal_collision"):
        reason = "collision after the goal"
    elif frames < config.min_frames:
        reason = f"only {frames} frames"
    clip = Path(out_dir) / spec.clip_name
    if reason is None:
        if clip.exists():
            shutil.rmtree(clip)
        (clip / "anno").mkdir(parents=True)
        (clip / "camera" / "rgb_front").mkdir(parents=True)
        for i, (anno, jpeg) in enumerate(zip(collector.annotations, collector.images, strict=True)):
            (clip / "anno" / f"{i:05d}.json.gz").write_bytes(anno)
            (clip / "camera" / "rgb_front" / f"{i:05d}.jpg").write_bytes(jpeg)
    return {
        "clip": spec.clip_name,
        "kept": reason is None,
        "frames": frames,
        "status": record["status"],
        "reason": reason,
        "record": record,
    }


def _record_task(args: tuple) -> dict:
    spec, out_dir, config = args
    result = record_route(spec, out_dir, config)
    result.pop("record")
    return result


def record_dataset(
    out_dir: str | Path,
    n_routes_per_type: int,
    seed: int = 0,
    val_routes_per_type: int = 1,
    config: RecorderConfig | None = None,
    types: tuple[str, ...] | None = None,
    max_attempts_factor: int = 2,
    workers: int = 1,
    progress: bool = True,
) -> dict:
    """Record ``n_routes_per_type`` successful expert clips of every scenario type into ``out_dir``.

    Routes come from :func:`moedrive.sim.scenarios.suite` with ``base_seed=seed``; a route the expert fails is
    replaced by the type's next route (at most ``max_attempts_factor * n`` tries per type). The last
    ``val_routes_per_type`` kept clips of each type form the validation split, listed one clip name per line
    in ``out_dir/val_clips.txt`` (the reader's ``val_clips`` file; ``train_clips.txt`` lists the rest). A
    ``summary.json`` reports counts, frames, failures and timing. ``workers > 1`` records routes in parallel
    (spawned) processes: call it from a ``__main__``-guarded script.
    """
    config = config or RecorderConfig()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    types = tuple(types or SCENARIO_TYPES)
    start = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_routes_per_type * len(types), desc="recording expert clips", unit="clip")
    kept: dict[str, list[dict]] = {t: [] for t in types}
    failures: list[dict] = []
    pool = None
    if workers > 1:
        # A process pool that fails loudly (BrokenProcessPool) if a worker dies, e.g. when an unguarded script
        # calls this (spawned workers re-import ``__main__``: keep the call under ``if __name__ == "__main__"``).
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"))
    try:
        next_index = dict.fromkeys(types, 0)
        while True:
            batch = []
            for sim_type in types:
                missing = n_routes_per_type - len(kept[sim_type])
                budget = max_attempts_factor * n_routes_per_type - next_index[sim_type]
                for _ in range(max(0, min(missing, budget))):
                    spec = suite(1, base_seed=seed, types=(sim_type,), first_index=next_index[sim_type])[0]
                    next_index[sim_type] += 1
                    batch.append(spec)
            if not batch:
                break
            tasks = [(spec, out_dir, config) for spec in batch]
            results = pool.map(_record_task, tasks) if pool is not None else map(_record_task, tasks)
            for spec, result in zip(batch, results, strict=True):
                result["route_id"], result["seed"], result["sim_type"] = (
                    spec.route_id,
                    spec.seed,
                    spec.sim_type,
                )
                if result["kept"]:
                    kept[spec.sim_type].append(result)
                    if bar is not None:
                        bar.update(1)
                else:
                    failures.append(result)
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
        if bar is not None:
            bar.close()
    val, train = [], []
    for sim_type in types:
        clips = sorted(kept[sim_type], key=lambda r: r["route_id"])
        n_val = min(val_routes_per_type, max(len(clips) - 1, 0)) if val_routes_per_type > 0 else 0
        train += [c["clip"] for c in clips[: len(clips) - n_val]]
        val += [c["clip"] for c in clips[len(clips) - n_val :]]
    (out_dir / VAL_LIST).write_text("".join(f"{name}\n" for name in val))
    (out_dir / TRAIN_LIST).write_text("".join(f"{name}\n" for name in train))
    summary = {
        "out_dir": str(out_dir),
        "seed": seed,
        "n_routes_per_type": n_routes_per_type,
        "clips": len(train) + len(val),
        "train_clips": len(train),
        "val_clips": len(val),
        "val_list": str(out_dir / VAL_LIST),
        "frames": int(sum(c["frames"] for clips in kept.values() for c in clips)),
        "per_type": {
            t: {"clips": len(kept[t]), "frames": int(sum(c["frames"] for c in kept[t]))} for t in types
        },
        "expert_failures": [{k: f[k] for k in ("clip", "status", "reason")} for f in failures],
        "camera": {
            "height": config.camera.height,
            "width": config.camera.width,
            "meters_per_pixel": config.camera.meters_per_pixel,
        },
        "wall_s": round(time.perf_counter() - start, 2),
    }
    (out_dir / SUMMARY).write_text(json.dumps(summary, indent=2))
    return summary

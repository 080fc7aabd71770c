"""Record expert demonstrations as Bench2Drive clips, so the Bench2Drive reader trains on them unchanged.

One clip per successful route, named ``<SimType>_Town01_Route<id>_Weather0``::

    <clip>/anno/00000.json.gz          one gzipped JSON per 10 Hz frame
    <clip>/camera/rgb_front/00000.jpg  the top-down camera frame of the same step
    <clip>/recording.json              the clip's completion marker, written last (see below)

Annotation keys (Bench2Drive's): ``x``, ``y`` (ego world position, m; highway-env's plane is used as-is, it is
left-handed like CARLA's), ``theta`` (compass heading = highway-env heading + pi/2, so the reader's
``phi = theta - pi/2`` transform yields (forward, right)), ``speed`` (m/s), ``x_target``/``y_target`` (the
route target point, world), ``next_command`` (CARLA RoadOption), ``only_ap_brake`` (false). Extra keys:
``throttle``/``steer``/``brake`` (the PID output applied), ``acceleration``/``steering`` (the physical command),
``light_state`` (-1 none ahead, 0 green, 1 yellow, 2 red), ``speed_limit`` (m/s), ``route_s``,
``route_completion``, ``sim_time``, ``expert``, ``reason``. No ``expert_assessment`` (there is no teacher).

Only routes the expert completes without any infraction are kept; the expert keeps driving ``post_goal_s``
after the goal so the last frames of the route still have 2 s of future waypoints. Same seed -> byte-identical
annotations (gzip with mtime 0, sorted keys, rounded floats), identical JPEGs and an identical marker.

**When is a clip complete** (what a re-run of the recorder and ``moedrive data index`` rely on):

1. A clip is written, frame by frame while the expert drives, into a hidden temp folder beside its final place,
   ``<out>/.<clip>.partial-<pid>`` (:func:`partial_dir`; ``pid`` is the writing process). A route the expert fails
   removes its temp folder.
2. When the route is kept, the **last** file written is ``recording.json`` (:data:`CLIP_MARKER`): format version,
   clip name, route id, seed, type, frame count, the byte size of every annotation and JPEG, and the recorder
   settings. Then the temp folder is renamed to ``<out>/<clip>`` (one ``os.rename``: the folder appears whole).
3. So a folder named like a clip is complete when its ``recording.json`` is present and consistent with the files:
   :func:`~moedrive.data.bench2drive.layout.clip_problem` checks that (the clip format, its marker and this rule
   live with the reader, in :mod:`moedrive.data.bench2drive.layout`, which this module imports).
   Bench2Drive's own clips carry no marker; a folder that has one is a recorder clip and must match it.
4. A ``.<clip>.partial-<pid>`` folder is never a clip: it is hidden (the index skips dot-folders) and has no
   marker until the rename. A re-run removes those whose process is gone, re-records them, and skips every clip
   that :func:`clip_problem` passes with the same route and settings.
5. A failed write (a full disk) removes the temp folder and raises :class:`RecordingWriteError` naming the file;
   ``moedrive sim record`` exits 1 with that one line. SIGTERM / SIGINT stop the workers, remove their temp
   folders and end with status 128 + signal; the workers also die with the parent on SIGKILL (Linux
   ``PR_SET_PDEATHSIG``, else a poll of the parent PID), leaving temp folders the next run removes.
"""

from __future__ import annotations

import contextlib
import errno
import gzip
import io
import json
import os
import re
import shutil
import signal
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from moedrive.data.bench2drive.layout import (
    ANNO_DIR,
    CAMERA_DIR,
    CLIP_MARKER,
    MARKER_CAMERA,
    MARKER_FORMAT,
    anno_file,
    clip_problem,
    image_file,
    read_marker,
)
from moedrive.run_folder import pid_alive

if TYPE_CHECKING:
    import numpy as np

    from moedrive.sim.camera import CameraConfig
    from moedrive.sim.closed_loop import StepState
    from moedrive.sim.scenarios import RouteSpec

MIN_FRAMES = 45
"""The reader skips clips under 21 frames and samples frames i in [0, frames - 26); 45 leaves 20 samples."""
JPEG_QUALITY = 90
VAL_LIST = "val_clips.txt"
TRAIN_LIST = "train_clips.txt"
SUMMARY = "summary.json"
"""The dataset summary in the output folder (written after every clip)."""
IMAGE_DIR = f"{CAMERA_DIR}/{MARKER_CAMERA}"
PARTIAL_INFIX = ".partial-"
_PARTIAL_NAME = re.compile(r"^\.(?P<clip>.+)\.partial-(?P<pid>[0-9]+)$")


class RecordingWriteError(Exception):
    """A clip file could not be written (e.g. a full disk); the clip's temp folder has been removed."""

    def __init__(self, path: str, reason: str) -> None:
        super().__init__(path, reason)  # both in args: the error pickles back from a worker process
        self.path, self.reason = path, reason

    def __str__(self) -> str:
        return f"cannot write {self.path}: {self.reason} (the clip was not kept; free space and re-run)"


class RecordingInterrupted(BaseException):
    """SIGTERM (or SIGHUP) reached the recording process. A ``BaseException`` like ``KeyboardInterrupt``, so no
    ``except Exception`` on the way (e.g. the closed loop's agent-crash handler) mistakes it for a failed route."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum

    def __str__(self) -> str:
        return f"interrupted by {signal.Signals(self.signum).name}"


def _default_camera() -> CameraConfig:
    from moedrive.sim.camera import CameraConfig

    return CameraConfig()


@dataclass
class RecorderConfig:
    camera: CameraConfig = field(default_factory=_default_camera)
    jpeg_quality: int = JPEG_QUALITY
    post_goal_s: float = 2.5
    min_frames: int = MIN_FRAMES

    def settings(self) -> dict[str, Any]:
        """What decides a clip's files besides its route (stored in the marker; a re-run with other settings
        re-records instead of reusing)."""
        return json.loads(
            json.dumps(
                {
                    "camera": asdict(self.camera),
                    "jpeg_quality": self.jpeg_quality,
                    "post_goal_s": self.post_goal_s,
                    "min_frames": self.min_frames,
                }
            )
        )


def frame_annotation(env, state: StepState, control_mapping) -> dict:
    """The Bench2Drive annotation of one step (state *before* the step's action is applied)."""
    from moedrive.sim.conventions import compass_from_heading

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
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="JPEG", quality=quality)
    return buffer.getvalue()


# ---------------------------------------------------------------------------------------------------------------
# Files: temp folder, marker, completeness
# ---------------------------------------------------------------------------------------------------------------


def partial_dir(out_dir: str | os.PathLike[str], clip: str, pid: int | None = None) -> Path:
    """The hidden temp folder a process writes ``clip`` into before renaming it to ``out_dir/clip``."""
    return Path(out_dir) / f".{clip}{PARTIAL_INFIX}{os.getpid() if pid is None else pid}"


def parse_partial(name: str) -> tuple[str, int] | None:
    """``(clip, pid)`` of a temp folder name, ``None`` for any other name."""
    match = _PARTIAL_NAME.match(name)
    return (match["clip"], int(match["pid"])) if match else None


def _write_file(path: Path, data: bytes) -> None:
    """Write one clip file (the single place the recorder writes clip bytes: tests make it fail)."""
    with open(path, "wb") as handle:
        handle.write(data)


def _write(path: Path, data: bytes) -> None:
    try:
        _write_file(path, data)
    except OSError as exc:
        raise RecordingWriteError(str(path), _os_reason(exc)) from exc


def _os_reason(exc: OSError) -> str:
    """``No space left on device (ENOSPC)``: the OS's words and the error's name."""
    code = exc.errno
    if code is None and exc.args and isinstance(exc.args[0], int):
        code = exc.args[0]
    words = exc.strerror or (os.strerror(code) if code else str(exc))
    return f"{words} ({errno.errorcode[code]})" if code in errno.errorcode else words


def _atomic_write_text(path: Path, text: str) -> None:
    """A dataset-level file (lists, summary): a temp file in the same folder, then ``os.replace``."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        _write(tmp, text.encode("utf-8"))
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def remove_stale_partials(out_dir: str | os.PathLike[str]) -> list[str]:
    """Remove the temp folders in ``out_dir`` whose writing process is gone; returns their names."""
    removed = []
    out_dir = Path(out_dir)
    with os.scandir(out_dir) as entries:
        names = [e.name for e in entries if e.is_dir(follow_symlinks=False)]
    for name in sorted(names):
        parsed = parse_partial(name)
        if parsed is None or (parsed[1] != os.getpid() and pid_alive(parsed[1])):
            continue
        shutil.rmtree(out_dir / name, ignore_errors=True)
        removed.append(name)
    return removed


class _ClipWriter:
    """``on_step`` callback writing each frame's annotation and JPEG into the clip's temp folder."""

    def __init__(self, folder: Path, config: RecorderConfig, control_mapping) -> None:
        self.folder = folder
        self.config = config
        self.control_mapping = control_mapping
        self.anno_bytes: list[int] = []
        self.jpeg_bytes: list[int] = []
        for sub in (ANNO_DIR, IMAGE_DIR):
            try:
                (folder / sub).mkdir(parents=True)
            except OSError as exc:
                raise RecordingWriteError(str(folder / sub), _os_reason(exc)) from exc

    def __call__(self, env, state: StepState) -> None:
        if state.observation.image is None:
            raise RuntimeError("the recorder needs the camera image in every observation")
        i = len(self.anno_bytes)
        anno = encode_annotation(frame_annotation(env, state, self.control_mapping))
        jpeg = encode_jpeg(state.observation.image, self.config.jpeg_quality)
        _write(self.folder / anno_file(i), anno)
        _write(self.folder / image_file(MARKER_CAMERA, i), jpeg)
        self.anno_bytes.append(len(anno))
        self.jpeg_bytes.append(len(jpeg))

    @property
    def frames(self) -> int:
        return len(self.anno_bytes)


def _route_keys(spec: RouteSpec, config: RecorderConfig) -> dict[str, Any]:
    return {
        "clip": spec.clip_name,
        "route_id": spec.route_id,
        "seed": spec.seed,
        "sim_type": spec.sim_type,
        "settings": config.settings(),
    }


def record_route(spec: RouteSpec, out_dir: str | Path, config: RecorderConfig | None = None) -> dict:
    """Drive the expert over ``spec`` and write its clip under ``out_dir`` if the route succeeds.

    The clip is written into :func:`partial_dir` and renamed to ``out_dir/<clip>`` after its marker (a clip
    already there is replaced). Returns ``{"clip", "kept", "frames", "status", "reason", "record"}``.

    Raises:
        RecordingWriteError: a file could not be written (the temp folder is removed, no clip is left).
    """
    from moedrive.sim import policies
    from moedrive.sim.closed_loop import EpisodeConfig, run_route
    from moedrive.sim.scoring import is_success

    config = config or RecorderConfig()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    episode = EpisodeConfig(camera=config.camera, post_goal_s=config.post_goal_s, render=True)
    tmp = partial_dir(out_dir, spec.clip_name)
    final = out_dir / spec.clip_name
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        writer = _ClipWriter(tmp, config, episode.control)
        record = run_route(spec, policies.ExpertPolicy(), config=episode, on_step=writer)
        frames = writer.frames
        reason = None
        if not is_success(record):
            reason = f"expert failed: {record['status']} ({record['meta']['termination']})"
        elif record["meta"].get("post_goal_collision"):
            reason = "collision after the goal"
        elif frames < config.min_frames:
            reason = f"only {frames} frames"
        if reason is None:
            marker = {
                "format": MARKER_FORMAT,
                **_route_keys(spec, config),
                "frames": frames,
                "status": record["status"],
                "anno_bytes": writer.anno_bytes,
                "jpeg_bytes": writer.jpeg_bytes,
            }
            _write(tmp / CLIP_MARKER, (json.dumps(marker, sort_keys=True) + "\n").encode("utf-8"))
            if final.exists():
                shutil.rmtree(final)
            try:
                os.rename(tmp, final)
            except OSError as exc:
                raise RecordingWriteError(str(final), _os_reason(exc)) from exc
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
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


# ---------------------------------------------------------------------------------------------------------------
# Worker processes that never outlive the recorder
# ---------------------------------------------------------------------------------------------------------------

_PR_SET_PDEATHSIG = 1


def _die_with_parent(parent_pid: int) -> None:
    """Make this worker die when ``parent_pid`` does: Linux ``prctl(PR_SET_PDEATHSIG, SIGKILL)``, elsewhere a
    daemon thread polling the parent PID."""
    armed = False
    if sys.platform.startswith("linux"):
        import ctypes

        try:
            libc = ctypes.CDLL(None, use_errno=True)
            armed = libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) == 0
        except (OSError, AttributeError):
            armed = False
    if os.getppid() != parent_pid:  # the parent died before the death signal was armed
        os._exit(1)
    if not armed:

        def watch() -> None:
            while os.getppid() == parent_pid:
                time.sleep(0.5)
            os._exit(1)

        threading.Thread(target=watch, name="moedrive-parent-watch", daemon=True).start()


def _worker_init(parent_pid: int) -> None:
    # Ctrl-C reaches the whole process group: only the parent handles it (it stops the workers).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _die_with_parent(parent_pid)


@contextlib.contextmanager
def _stop_signals_raise() -> Iterator[None]:
    """While recording, SIGTERM and SIGHUP raise :class:`RecordingInterrupted` in the main thread, so the
    ``finally`` blocks run (workers stopped, temp folders removed, semaphores released) and the exit status says
    the run was interrupted. Without this, SIGTERM ends Python without any clean-up: orphaned workers and the
    resource tracker's "leaked semaphore objects" warning."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, _frame):
        raise RecordingInterrupted(signum)

    wanted = [signal.SIGTERM] + ([signal.SIGHUP] if hasattr(signal, "SIGHUP") else [])
    previous = {s: signal.signal(s, handler) for s in wanted}
    try:
        yield
    finally:
        for s, old in previous.items():
            signal.signal(s, old)


def _stop_pool(pool, graceful: bool) -> None:
    """Shut the pool down; on an error or interruption, kill the workers first instead of waiting for them."""
    if graceful:
        pool.shutdown(wait=True)
        return
    processes = list(getattr(pool, "_processes", {}).values())  # concurrent.futures keeps no public handle
    for process in processes:
        with contextlib.suppress(Exception):
            process.kill()
    pool.shutdown(wait=True, cancel_futures=True)
    for process in processes:
        with contextlib.suppress(Exception):
            process.join(timeout=10)


# ---------------------------------------------------------------------------------------------------------------
# A dataset
# ---------------------------------------------------------------------------------------------------------------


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

    Re-running into the same ``out_dir`` resumes: clips already complete for the same route and settings
    (:func:`clip_problem`) are kept as they are (``reused_clips`` in the summary), temp folders of dead
    processes are removed (``removed_partials``) and their clips recorded again.

    Raises:
        RecordingWriteError: a clip file could not be written (the clips finished before it are kept).
        RecordingInterrupted: SIGTERM / SIGHUP (``KeyboardInterrupt`` for SIGINT); workers are stopped first.
    """
    from moedrive.sim.scenarios import SCENARIO_TYPES, suite

    config = config or RecorderConfig()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    types = tuple(types or SCENARIO_TYPES)
    start = time.perf_counter()
    with contextlib.suppress(FileNotFoundError):  # a summary only ever describes a finished run
        (out_dir / SUMMARY).unlink()
    removed = remove_stale_partials(out_dir)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_routes_per_type * len(types), desc="recording expert clips", unit="clip")
    kept: dict[str, list[dict]] = {t: [] for t in types}
    failures: list[dict] = []
    reused = 0
    pool = None
    graceful = False
    try:
        with _stop_signals_raise():
            if workers > 1:
                # A process pool that fails loudly (BrokenProcessPool) if a worker dies, e.g. when an unguarded
                # script calls this (spawned workers re-import ``__main__``: keep the call under
                # ``if __name__ == "__main__"``). Its workers die with this process (see _worker_init).
                import multiprocessing
                from concurrent.futures import ProcessPoolExecutor

                pool = ProcessPoolExecutor(
                    workers,
                    mp_context=multiprocessing.get_context("spawn"),
                    initializer=_worker_init,
                    initargs=(os.getpid(),),
                )
            next_index = dict.fromkeys(types, 0)
            while True:
                batch = []
                for sim_type in types:
                    missing = n_routes_per_type - len(kept[sim_type])
                    budget = max_attempts_factor * n_routes_per_type - next_index[sim_type]
                    for _ in range(max(0, min(missing, budget))):
                        spec = suite(1, base_seed=seed, types=(sim_type,), first_index=next_index[sim_type])[
                            0
                        ]
                        next_index[sim_type] += 1
                        batch.append(spec)
                if not batch:
                    break
                todo = []
                for spec in batch:
                    clip = out_dir / spec.clip_name
                    if clip_problem(clip, _route_keys(spec, config)) is None:
                        marker = read_marker(clip) or {}
                        kept[spec.sim_type].append(
                            {"clip": spec.clip_name, "frames": int(marker["frames"]), "reused": True,
                             "route_id": spec.route_id, "seed": spec.seed, "sim_type": spec.sim_type}
                        )  # fmt: skip
                        reused += 1
                        if bar is not None:
                            bar.update(1)
                    else:
                        todo.append(spec)
                tasks = [(spec, out_dir, config) for spec in todo]
                results = pool.map(_record_task, tasks) if pool is not None else map(_record_task, tasks)
                for spec, result in zip(todo, results, strict=True):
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
            graceful = True
    finally:
        if pool is not None:
            _stop_pool(pool, graceful)
        if not graceful:
            remove_stale_partials(out_dir)  # the killed workers' unfinished clips
        if bar is not None:
            bar.close()
    val, train = [], []
    for sim_type in types:
        clips = sorted(kept[sim_type], key=lambda r: r["route_id"])
        n_val = min(val_routes_per_type, max(len(clips) - 1, 0)) if val_routes_per_type > 0 else 0
        train += [c["clip"] for c in clips[: len(clips) - n_val]]
        val += [c["clip"] for c in clips[len(clips) - n_val :]]
    _atomic_write_text(out_dir / VAL_LIST, "".join(f"{name}\n" for name in val))
    _atomic_write_text(out_dir / TRAIN_LIST, "".join(f"{name}\n" for name in train))
    summary = {
        "out_dir": str(out_dir),
        "seed": seed,
        "n_routes_per_type": n_routes_per_type,
        "clips": len(train) + len(val),
        "train_clips": len(train),
        "val_clips": len(val),
        "val_list": str(out_dir / VAL_LIST),
        "frames": int(sum(c["frames"] for clips in kept.values() for c in clips)),
        "reused_clips": reused,
        "removed_partials": len(removed),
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
    _atomic_write_text(out_dir / SUMMARY, json.dumps(summary, indent=2))
    return summary

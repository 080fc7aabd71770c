"""From one clip's per-frame annotations to training samples, exactly as GEMINUS' preprocessing does.

* ``length`` = number of annotation files - 1 (the last frame is dropped: it has no teacher output, see
  below).
* A clip with ``length < 21`` is skipped (``too_few_frames``); sample frames are ``i in [0, length - 25)``. So
  a clip with ``21 <= length < 26`` is kept, as GEMINUS keeps it, but gives no sample; the index counts it as
  a clip and lists it under ``empty_clips`` in the summary.
* Waypoints: the ego positions at frames ``i+5, i+10, i+15, i+20`` (0.5 ... 2.0 s at 10 Hz), and the route
  target point ``(x_target, y_target)``, in frame ``i``'s ego frame: ``phi = theta - pi/2``, ``R = [[cos phi,
  sin phi], [-sin phi, cos phi]]``, ``local = R (p - p_ego)`` = (forward, right) in metres. ``theta`` is the
  compass heading (0 = north = world -y).
* Command: CARLA RoadOption ``next_command`` (VOID -1, LEFT 1 ... CHANGELANERIGHT 6); -1 becomes 4
  (LANEFOLLOW), then minus one gives the one-hot index 0..5. Anything else is an :class:`InvalidCommandError`.
* NaN heading: TCP's loader (and so GEMINUS) replaces a NaN ``theta`` by 0, which expresses that sample's
  waypoints in the world axes. moedrive does the same by default (``nan_heading="zero"``) and counts the
  zeroed frames in the summary (``nan_heading``, ``zeroed_headings``); ``nan_heading="skip"`` skips such a
  clip instead, and a strict index build (``moedrive data index --strict``) refuses it.
* Plausibility: a finite value no car can have is an :class:`ImplausibleValueError` (``implausible``): a
  position or target coordinate beyond ``MAX_COORDINATE`` m, a speed beyond ``MAX_SPEED`` m/s, or a jump
  between consecutive frames faster than ``MAX_SPEED`` at the 10 Hz frame rate (e.g. 1e6 m waypoints).

Teacher offset (decided from the collector): at step ``f`` Bench2Drive's data agent writes ``anno/f`` and the
expert output it computed at that step to ``expert_assessment/(f-1).npz``. So npz ``i`` holds the expert's
step ``i+1`` output, and npz files exist for frames ``0 .. length-1`` only (hence ``length``). GEMINUS and
Bench2DriveZoo's TCP preprocessing pair sample frame ``i`` with npz ``i``, and moedrive matches them: the
teacher target of sample frame ``i`` is ``expert_assessment/{i:05d}.npz`` (the expert's output 0.1 s after the
camera frame). The other reading, npz ``i-1`` (the expert's step-``i`` output), is rejected: it leaves frame 0
without a target although the sample range starts at 0, and it would not be the targets GEMINUS' results were
trained with.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from moedrive.data.bench2drive.errors import (
    BadValueError,
    ImplausibleValueError,
    InvalidCommandError,
    NanHeadingError,
)
from moedrive.data.bench2drive.layout import anno_file
from moedrive.geometry import world_to_ego  # the shared world -> ego transform (re-exported here)
from moedrive.types import NUM_COMMANDS, NUM_WAYPOINTS

MIN_LENGTH = 21
"""GEMINUS skips clips whose ``length`` (annotation files - 1) is below this (1 input + 20 future frames)."""
SAMPLE_MARGIN = 25
"""Sample frames are ``[0, length - SAMPLE_MARGIN)``."""
WAYPOINT_STRIDE = 5
"""Frames between waypoints: 0.5 s at 10 Hz."""
WAYPOINT_OFFSETS = tuple(WAYPOINT_STRIDE * (k + 1) for k in range(NUM_WAYPOINTS))  # (5, 10, 15, 20)
FUTURE_FRAMES = WAYPOINT_OFFSETS[-1]
ROAD_OPTIONS = (-1, 1, 2, 3, 4, 5, 6)
"""CARLA RoadOption values: VOID, LEFT, RIGHT, STRAIGHT, LANEFOLLOW, CHANGELANELEFT, CHANGELANERIGHT."""
NAN_HEADING_MODES = ("zero", "skip")
"""``zero``: a NaN heading is 0 (TCP's loader, the default); ``skip``: skip the clip."""
FRAME_DT = 0.1
"""Seconds between consecutive annotations (Bench2Drive and the embedded recorder: 10 Hz)."""
MAX_SPEED = 100.0
"""m/s (360 km/h): no car in CARLA goes faster; a faster speed or frame-to-frame jump is implausible."""
MAX_COORDINATE = 1.0e5
"""m: CARLA's largest towns span about 10 km; a coordinate beyond 100 km is a broken annotation."""

EGO_KEYS = ("x", "y", "theta", "speed", "x_target", "y_target", "next_command")
"""Annotation keys read at a sample frame."""
FUTURE_KEYS = ("x", "y")
"""Annotation keys read at a frame that is only a future waypoint."""


def clip_length(n_annotations: int) -> int:
    """GEMINUS' ``length``: the number of annotation files minus the dropped last frame."""
    return n_annotations - 1


def sample_frames(length: int) -> range:
    """The sample frames of a clip of ``length`` (empty below ``MIN_LENGTH``)."""
    if length < MIN_LENGTH:
        return range(0)
    return range(0, max(0, length - SAMPLE_MARGIN))


def command_index(raw: object) -> int:
    """One-hot index 0..5 of a RoadOption value; raises ``ValueError`` for anything else."""
    if isinstance(raw, bool) or not isinstance(raw, (int, float)) or raw not in ROAD_OPTIONS:
        raise ValueError(f"next_command must be one of {ROAD_OPTIONS}, got {raw!r}")
    value = int(raw)
    return (4 if value == -1 else value) - 1


def command_one_hot(index: int) -> np.ndarray:
    """The 6-vector for a command index."""
    one_hot = np.zeros(NUM_COMMANDS, dtype=np.float32)
    one_hot[index] = 1.0
    return one_hot


@dataclass
class ClipTrack:
    """The annotation values one clip's samples need (float64; ``command`` holds the raw RoadOption).

    ``x``/``y`` cover frames ``0 .. last sample + 20``; the other fields cover the sample frames.
    """

    x: np.ndarray
    y: np.ndarray
    theta: np.ndarray
    speed: np.ndarray
    x_target: np.ndarray
    y_target: np.ndarray
    command: list[object]


@dataclass
class SampleArrays:
    """The numeric part of a clip's samples (one row per sample frame)."""

    frames: np.ndarray  # int32 [n]
    speed: np.ndarray  # f32 [n]
    target_point: np.ndarray  # f32 [n, 2]
    command: np.ndarray  # int8 [n], index 0..5
    waypoints: np.ndarray  # f32 [n, 4, 2]
    zeroed_heading_frames: list[int]  # frames whose NaN theta was replaced by 0 (nan_heading="zero")


def empty_samples() -> SampleArrays:
    """The samples of a clip that gives none."""
    return SampleArrays(
        frames=np.zeros(0, np.int32),
        speed=np.zeros(0, np.float32),
        target_point=np.zeros((0, 2), np.float32),
        command=np.zeros(0, np.int8),
        waypoints=np.zeros((0, NUM_WAYPOINTS, 2), np.float32),
        zeroed_heading_frames=[],
    )


def _first_bad(values: np.ndarray) -> int | None:
    bad = np.flatnonzero(~np.isfinite(values))
    return int(bad[0]) if bad.size else None


def check_plausible(clip: str, track: ClipTrack) -> None:
    """Refuse finite values no car can have (see the module docstring); all values must be finite already."""
    for key, values in (
        ("x", track.x),
        ("y", track.y),
        ("x_target", track.x_target),
        ("y_target", track.y_target),
    ):
        far = np.flatnonzero(np.abs(values) > MAX_COORDINATE)
        if far.size:
            frame = int(far[0])
            raise ImplausibleValueError(
                clip,
                f"coordinate beyond {MAX_COORDINATE:g} m",
                path=anno_file(frame),
                key=key,
                value=float(values[frame]),
            )
    fast = np.flatnonzero(np.abs(track.speed) > MAX_SPEED)
    if fast.size:
        frame = int(fast[0])
        raise ImplausibleValueError(
            clip,
            f"speed beyond {MAX_SPEED:g} m/s",
            path=anno_file(frame),
            key="speed",
            value=float(track.speed[frame]),
        )
    step = np.hypot(np.diff(track.x), np.diff(track.y)) / FRAME_DT  # m/s between frame f and f + 1
    jumps = np.flatnonzero(step > MAX_SPEED)
    if jumps.size:
        frame = int(jumps[0]) + 1
        raise ImplausibleValueError(
            clip,
            f"position jumps {step[frame - 1] * FRAME_DT:.1f} m from frame {frame - 1} "
            f"({step[frame - 1]:.0f} m/s at {1 / FRAME_DT:g} Hz, faster than any car: {MAX_SPEED:g} m/s)",
            path=anno_file(frame),
            key="x, y",
        )


def build_samples(clip: str, track: ClipTrack, nan_heading: str = "zero") -> SampleArrays:
    """Samples of one clip from its track (see the module docstring for the rules).

    Raises:
        NanHeadingError: a NaN ``theta`` at a sample frame with ``nan_heading="skip"``.
        BadValueError: a non-finite position, speed, target, or an infinite heading.
        ImplausibleValueError: a coordinate, speed or frame-to-frame jump no car can have.
        InvalidCommandError: a ``next_command`` that is not a RoadOption.
    """
    if nan_heading not in NAN_HEADING_MODES:
        raise ValueError(f"nan_heading must be one of {NAN_HEADING_MODES}, got {nan_heading!r}")
    n = len(track.theta)
    frames = np.arange(n)
    for key, values in (("x", track.x), ("y", track.y)):
        if (bad := _first_bad(values)) is not None:
            raise BadValueError(
                clip, "position is not finite", path=anno_file(bad), key=key, value=float(values[bad])
            )
    for key, values in (("speed", track.speed), ("x_target", track.x_target), ("y_target", track.y_target)):
        if (bad := _first_bad(values)) is not None:
            raise BadValueError(
                clip, "value is not finite", path=anno_file(bad), key=key, value=float(values[bad])
            )
    check_plausible(clip, track)
    theta = track.theta.copy()
    if (bad := _first_bad(np.where(np.isnan(theta), 0.0, theta))) is not None:
        raise BadValueError(
            clip, "heading is infinite", path=anno_file(bad), key="theta", value=float(theta[bad])
        )
    nan_frames = [int(f) for f in np.flatnonzero(np.isnan(theta))]
    if nan_frames and nan_heading == "skip":
        raise NanHeadingError(
            clip,
            f"heading is NaN at {len(nan_frames)} sample frame(s) "
            "(nan_heading='zero' treats it as 0 like GEMINUS)",
            path=anno_file(nan_frames[0]),
            key="theta",
            value=float("nan"),
        )
    theta[nan_frames] = 0.0

    commands = np.empty(n, dtype=np.int8)
    for frame, raw in enumerate(track.command):
        try:
            commands[frame] = command_index(raw)
        except ValueError:
            raise InvalidCommandError(
                clip,
                f"not a CARLA RoadOption {ROAD_OPTIONS}",
                path=anno_file(frame),
                key="next_command",
                value=raw,
            ) from None

    xy = np.stack([track.x, track.y], axis=-1)
    ego = xy[frames]
    future = xy[frames[:, None] + np.asarray(WAYPOINT_OFFSETS)[None, :]]  # [n, 4, 2]
    waypoints = world_to_ego(future, ego[:, None, :], theta[:, None])
    target = world_to_ego(np.stack([track.x_target, track.y_target], axis=-1), ego, theta)
    return SampleArrays(
        frames=frames.astype(np.int32),
        speed=track.speed.astype(np.float32),
        target_point=target.astype(np.float32),
        command=commands,
        waypoints=waypoints.astype(np.float32),
        zeroed_heading_frames=nan_frames,
    )

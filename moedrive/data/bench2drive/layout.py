"""The Bench2Drive clip format on disk: folder and file names, and when a recorded clip is complete.

One module for the format that the reader (:mod:`moedrive.data.bench2drive.scan`) and the embedded simulator's
writer (:mod:`moedrive.sim.recorder`) share; it imports nothing but the standard library. A clip folder is
named ``<ScenarioType>_Town<XX>_Route<id>_Weather<id>`` (:data:`CLIP_NAME`) and holds::

    <clip>/anno/00000.json.gz                  one gzipped JSON annotation per 10 Hz frame
    <clip>/camera/<camera>/00000.jpg           each camera's frame of the same step
    <clip>/expert_assessment/00000.npz         the teacher's feature and value (Bench2Drive's clips only)
    <clip>/recording.json                      the recorder's completion marker (its clips only, written last)

**When is a recorded clip complete.** Bench2Drive's own clips carry no marker. A clip of the embedded recorder
is complete when its ``recording.json`` (:data:`CLIP_MARKER`) is present and consistent with the files:
:func:`clip_problem` checks that cheaply (one small JSON read, one directory listing and one ``stat`` per file,
nothing decoded) and returns ``None`` or the reason. The recorder writes the marker last, into a hidden temp
folder it then renames into place, so a folder whose name starts with ``.`` is never a clip (the index skips it).
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

CLIP_NAME = re.compile(
    r"^(?P<type>[A-Za-z][A-Za-z0-9]*)_Town(?P<town>[0-9]+[A-Za-z]*)"
    r"_Route(?P<route>[0-9]+)_Weather(?P<weather>[0-9]+)$"
)
"""A well-formed clip folder name."""

ANNO_DIR = "anno"
CAMERA_DIR = "camera"
TEACHER_DIR = "expert_assessment"
ANNO_SUFFIX = ".json.gz"
IMAGE_SUFFIX = ".jpg"

CLIP_MARKER = "recording.json"
"""The recorder's completion marker (see the module docstring)."""
MARKER_FORMAT = 1
MARKER_CAMERA = "rgb_front"
"""The one camera a recorded clip holds (and :func:`clip_problem` checks)."""


def anno_file(frame: int) -> str:
    """Path of a frame's annotation, relative to the clip folder."""
    return f"{ANNO_DIR}/{frame:05d}{ANNO_SUFFIX}"


def image_file(camera: str, frame: int) -> str:
    """Path of a frame's camera JPEG, relative to the clip folder."""
    return f"{CAMERA_DIR}/{camera}/{frame:05d}{IMAGE_SUFFIX}"


def teacher_file(frame: int) -> str:
    """Path of an ``expert_assessment`` npz, relative to the clip folder."""
    return f"{TEACHER_DIR}/{frame:05d}.npz"


def read_marker(clip_dir: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The clip's ``recording.json``, ``None`` when absent or unreadable."""
    try:
        with open(Path(clip_dir) / CLIP_MARKER, encoding="utf-8") as handle:
            marker = json.load(handle)
    except (OSError, ValueError):
        return None
    return marker if isinstance(marker, dict) else None


def clip_problem(clip_dir: str | os.PathLike[str], expect: dict[str, Any] | None = None) -> str | None:
    """Why ``clip_dir`` is not a complete recorder clip (``None`` when it is).

    Complete: ``recording.json`` (:data:`CLIP_MARKER`) is present and readable, its format is known, the
    ``anno/`` and ``camera/rgb_front/`` folders hold exactly its ``frames`` files, and each has the byte size the
    marker recorded (so a 0-byte or truncated file, a missing frame, or a stray extra frame is a problem). Reads
    one small JSON and stats the files; decodes nothing. ``expect``: marker keys that must also be equal (the
    recorder passes the route and its settings, so a clip recorded differently is redone).
    """
    clip_dir = Path(clip_dir)
    if not (clip_dir / CLIP_MARKER).is_file():
        return f"no {CLIP_MARKER} (an unfinished recording)"
    marker = read_marker(clip_dir)
    if marker is None:
        return f"{CLIP_MARKER} is unreadable"
    if marker.get("format") != MARKER_FORMAT:
        return f"{CLIP_MARKER} has format {marker.get('format')!r}, expected {MARKER_FORMAT}"
    frames = marker.get("frames")
    sizes = {"anno_bytes": marker.get("anno_bytes"), "jpeg_bytes": marker.get("jpeg_bytes")}
    if not isinstance(frames, int) or frames < 1:
        return f"{CLIP_MARKER}: frames must be a positive integer, got {frames!r}"
    for key, value in sizes.items():
        if not isinstance(value, list) or len(value) != frames:
            return f"{CLIP_MARKER}: {key} must list {frames} sizes"
    for key, value in (expect or {}).items():
        if marker.get(key) != value:
            return f"{CLIP_MARKER}: {key} is {marker.get(key)!r}, this recording wants {value!r}"
    image_dir = f"{CAMERA_DIR}/{MARKER_CAMERA}"
    for folder, suffix in ((ANNO_DIR, ANNO_SUFFIX), (image_dir, IMAGE_SUFFIX)):
        try:
            count = sum(1 for name in os.listdir(clip_dir / folder) if name.endswith(suffix))
        except OSError:
            return f"{folder}/ is missing"
        if count != frames:
            return f"{folder}/ holds {count} files, {CLIP_MARKER} says {frames}"
    for i in range(frames):
        for name, expected in (
            (anno_file(i), sizes["anno_bytes"][i]),
            (image_file(MARKER_CAMERA, i), sizes["jpeg_bytes"][i]),
        ):
            try:
                size = os.stat(clip_dir / name).st_size
            except OSError:
                return f"{name} is missing"
            if size != expected:
                return f"{name} has {size} bytes, {CLIP_MARKER} says {expected}"
    return None

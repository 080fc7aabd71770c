"""Tiny Bench2Drive-format clips for tests and benchmarks, and hooks that break them in each known way.

A generated clip is a vehicle driving a circular arc (constant speed and yaw rate), so its future waypoints
have a closed form to check against: after ``dt`` seconds at speed ``v`` and yaw rate ``w`` (compass heading,
positive = clockwise = turning right) the ego frame offset is ``forward = v/w sin(w dt)``, ``right = v/w (1 -
cos(w dt))``. Files follow the published layout: ``anno/NNNNN.json.gz`` (real key names),
``camera/<camera>/NNNNN.jpg`` (JPEG, quality 20 like Bench2Drive) and ``expert_assessment/NNNNN.npz`` written
the way the Bench2Drive collector does it: the expert output of step ``f`` goes to npz ``f-1``, so npz ``i``
holds :func:`expert_output` of step ``i+1``. Nothing large is ever committed: tests write into ``tmp_path``.
"""

from __future__ import annotations

import gzip
import io
import json
import math
import os
import shutil
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from moedrive.data.bench2drive.layout import (
    ANNO_DIR,
    CAMERA_DIR,
    TEACHER_DIR,
    anno_file,
    image_file,
    teacher_file,
)
from moedrive.types import TEACHER_FEATURE_DIM

FRAME_DT = 0.1  # s, Bench2Drive's 10 Hz
TARGET_LOOKAHEAD = 3.0  # s ahead on the path: where the generated route target point sits
DEFECTS = (
    "truncated_jpeg",
    "corrupt_jpeg",
    "missing_image",
    "truncated_gzip",
    "bad_json",
    "missing_key",
    "bad_value",
    "nan_heading",
    "bad_command",
    "missing_frame",
    "missing_teacher",
    "corrupt_teacher",
    "empty_jpeg",
    "empty_gzip",
    "position_jump",
    "huge_value",
    "zeroed_jpeg",
    "anno_symlink_loop",
    "camera_symlink_loop",
    "anno_is_file",
    "image_is_folder",
    "huge_integer",
    "deep_json",
    "nested_json",
    "huge_jpeg_header",
)
"""What :func:`break_clip` can do to a clip (too few frames and unknown types are made by naming/length)."""


@dataclass(frozen=True)
class Motion:
    """A constant-speed, constant-yaw-rate drive in CARLA's world frame (x east, y south; compass theta)."""

    x0: float
    y0: float
    theta0: float
    speed: float
    yaw_rate: float

    @classmethod
    def from_seed(cls, seed: int) -> Motion:
        rng = np.random.default_rng(seed)
        return cls(
            x0=float(rng.uniform(-200, 200)),
            y0=float(rng.uniform(-200, 200)),
            theta0=float(rng.uniform(0, 2 * math.pi)),
            speed=float(rng.uniform(2.0, 10.0)),
            yaw_rate=float(rng.uniform(-0.2, 0.2)),
        )

    def pose(self, t: float) -> tuple[float, float, float]:
        """World ``(x, y, theta)`` at time ``t`` (compass ``theta`` points along ``(sin, -cos)``)."""
        theta = self.theta0 + self.yaw_rate * t
        if abs(self.yaw_rate) < 1e-9:
            dx, dy = self.speed * t * math.sin(self.theta0), -self.speed * t * math.cos(self.theta0)
        else:
            r = self.speed / self.yaw_rate
            dx, dy = (
                r * (math.cos(self.theta0) - math.cos(theta)),
                r * (math.sin(self.theta0) - math.sin(theta)),
            )
        return self.x0 + dx, self.y0 + dy, theta % (2 * math.pi)

    def command(self, frame: int) -> int:
        """A plausible RoadOption: VOID at the first frame, then LEFT/RIGHT on a turn, else LANEFOLLOW."""
        if frame == 0:
            return -1
        if self.yaw_rate > 0.03:
            return 2
        if self.yaw_rate < -0.03:
            return 1
        return 4


def expert_output(seed: int, step: int) -> np.ndarray:
    """The generated expert's ``arr_0`` at a step: feature (1536 in [0, 1)), value, action index.

    The value is ``0.01 * step`` and the action ``step % 39``: a test can tell which step a target is from.
    """
    feature = np.random.default_rng([seed, step]).random(TEACHER_FEATURE_DIM, dtype=np.float32)
    return np.concatenate([feature, np.array([0.01 * step, step % 39], dtype=np.float32)])


def annotation(motion: Motion, frame: int) -> dict:
    """One frame's annotation with the real Bench2Drive key names."""
    x, y, theta = motion.pose(frame * FRAME_DT)
    x_target, y_target, _ = motion.pose(frame * FRAME_DT + TARGET_LOOKAHEAD)
    return {
        "x": x,
        "y": y,
        "theta": theta,
        "speed": motion.speed,
        "x_target": x_target,
        "y_target": y_target,
        "next_command": motion.command(frame),
        "only_ap_brake": False,
        "throttle": 0.5,
        "steer": 0.0,
        "brake": 0.0,
        "acceleration": [0.0, 0.0, 0.0],
        "angular_velocity": [0.0, 0.0, motion.yaw_rate],
        "bounding_boxes": [],
    }


def frame_image(seed: int, frame: int, image_size: tuple[int, int]) -> np.ndarray:
    """A smooth RGB test picture; the top-left 16x16 block's red level is ``(8 * frame) % 256``."""
    height, width = image_size
    yy, xx = np.mgrid[0:height, 0:width]
    image = np.stack(
        [
            (xx * 255 // max(1, width - 1)),
            (yy * 255 // max(1, height - 1)),
            np.full_like(xx, (37 * seed) % 256),
        ],
        axis=-1,
    ).astype(np.uint8)
    bar = (frame * 7) % width
    image[:, bar : bar + 4] = 255
    image[:16, :16] = ((8 * frame) % 256, 0, 0)
    return image


def write_clip(
    root: str | os.PathLike[str],
    name: str,
    *,
    n_frames: int = 40,
    image_size: tuple[int, int] = (90, 160),
    seed: int = 0,
    teacher: bool = True,
    camera: str = "rgb_front",
    image_frames: Iterable[int] | None = None,
    teacher_frames: Iterable[int] | None = None,
    motion: Motion | None = None,
    jpeg_quality: int = 20,
) -> Path:
    """Write one clip folder ``root/name`` with ``n_frames`` annotations.

    Args:
        image_frames: frames that get a JPEG (default: all). Samples read frames ``0 .. n_frames - 27`` only.
        teacher_frames: frames whose npz is written (default: all, ``0 .. n_frames - 2``).
        motion: the drive (default: :meth:`Motion.from_seed`).
    """
    clip = Path(root) / name
    motion = motion or Motion.from_seed(seed)
    (clip / ANNO_DIR).mkdir(parents=True, exist_ok=True)
    (clip / CAMERA_DIR / camera).mkdir(parents=True, exist_ok=True)
    for frame in range(n_frames):
        payload = json.dumps(annotation(motion, frame)).encode()
        (clip / anno_file(frame)).write_bytes(gzip.compress(payload, compresslevel=1, mtime=0))
    for frame in range(n_frames) if image_frames is None else image_frames:
        Image.fromarray(frame_image(seed, frame, image_size)).save(
            clip / image_file(camera, frame), "JPEG", quality=jpeg_quality
        )
    if teacher:
        (clip / TEACHER_DIR).mkdir(exist_ok=True)
        for frame in range(n_frames - 1) if teacher_frames is None else teacher_frames:
            np.savez(
                clip / teacher_file(frame), expert_output(seed, frame + 1)
            )  # step f's output goes under f - 1
    return clip


def write_dataset(
    root: str | os.PathLike[str],
    clip_names: Sequence[str],
    *,
    seed: int = 0,
    link: bool = False,
    **clip_kwargs: object,
) -> list[Path]:
    """Write several clips (``seed + k`` for the k-th, unless ``link``).

    Args:
        link: write the first clip only and hard-link (or copy) its files into the others -- a cheap way to
            make a thousand identical clips. :func:`break_clip` replaces files, so breaking one never breaks
            the rest.
        clip_kwargs: passed to :func:`write_clip`.
    """
    if not link:
        return [write_clip(root, name, seed=seed + k, **clip_kwargs) for k, name in enumerate(clip_names)]
    first = write_clip(root, clip_names[0], seed=seed, **clip_kwargs)
    files = [p.relative_to(first) for p in sorted(first.rglob("*")) if p.is_file()]
    dirs = sorted({f.parent for f in files})
    clips = [first]
    for name in clip_names[1:]:
        clip = Path(root) / name
        for d in dirs:
            (clip / d).mkdir(parents=True, exist_ok=True)
        for f in files:
            try:
                os.link(first / f, clip / f)
            except OSError:
                shutil.copyfile(first / f, clip / f)
        clips.append(clip)
    return clips


def _replace(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)  # a new file: hard-linked twins keep their content


def _rewrite_annotation(clip: Path, frame: int, change: dict, drop: str | None = None) -> None:
    path = clip / anno_file(frame)
    anno = json.loads(gzip.decompress(path.read_bytes()))
    anno.update(change)
    if drop is not None:
        del anno[drop]
    _replace(path, gzip.compress(json.dumps(anno).encode(), mtime=0))


def break_clip(
    clip_dir: str | os.PathLike[str],
    defect: str,
    *,
    frame: int = 0,
    camera: str = "rgb_front",
    key: str = "theta",
) -> Path:
    """Damage one file of a clip in the way ``defect`` names (see :data:`DEFECTS`); returns that file."""
    clip = Path(clip_dir)
    image, anno, npz = clip / image_file(camera, frame), clip / anno_file(frame), clip / teacher_file(frame)
    if defect == "truncated_jpeg":
        _replace(image, image.read_bytes()[: image.stat().st_size // 2])
    elif defect == "corrupt_jpeg":  # garbage Huffman code counts: the header parses, libjpeg's decode fails
        data = bytearray(image.read_bytes())
        dht = data.index(b"\xff\xc4")  # define-Huffman-table marker, length (2), class/id (1), 16 counts
        data[dht + 5 : dht + 21] = b"\xff" * 16
        _replace(image, bytes(data))
    elif defect == "missing_image":
        image.unlink()
        return image
    elif defect == "truncated_gzip":
        _replace(anno, anno.read_bytes()[: max(12, anno.stat().st_size // 2)])
    elif defect == "bad_json":
        _replace(anno, gzip.compress(b'{"x": 1.0, "y":', mtime=0))
    elif defect == "missing_key":
        _rewrite_annotation(clip, frame, {}, drop=key)
    elif defect == "bad_value":
        _rewrite_annotation(clip, frame, {key: None})
    elif defect == "nan_heading":
        _rewrite_annotation(clip, frame, {"theta": float("nan")})
    elif defect == "bad_command":
        _rewrite_annotation(clip, frame, {"next_command": 9})
    elif defect == "missing_frame":
        anno.unlink()
        return anno
    elif defect == "missing_teacher":
        shutil.rmtree(clip / TEACHER_DIR)
        return clip / TEACHER_DIR
    elif defect == "empty_jpeg":  # a write that never finished (killed recorder, full disk)
        _replace(image, b"")
    elif defect == "empty_gzip":
        _replace(anno, b"")
    elif defect == "position_jump":  # 50 m in one 0.1 s frame: 500 m/s
        position = json.loads(gzip.decompress(anno.read_bytes()))
        _rewrite_annotation(clip, frame, {"x": position["x"] + 50.0})
    elif defect == "huge_value":
        _rewrite_annotation(clip, frame, {key: 1.0e6})
    elif defect == "zeroed_jpeg":  # zeros in the middle, markers and length intact, written in place
        size = image.stat().st_size
        with open(image, "r+b") as f:
            f.seek(size // 3)
            f.write(bytes(size // 3))
    elif defect == "corrupt_teacher":
        buffer = io.BytesIO()
        np.savez(buffer, np.zeros(7, dtype=np.float32))
        _replace(npz, buffer.getvalue())
        return npz
    elif defect == "anno_symlink_loop":  # anno -> anno.loop -> anno
        shutil.rmtree(clip / ANNO_DIR)
        os.symlink("anno.loop", clip / ANNO_DIR)
        os.symlink(ANNO_DIR, clip / "anno.loop")
        return clip / ANNO_DIR
    elif defect == "camera_symlink_loop":
        shutil.rmtree(image.parent)
        os.symlink(image.parent.name, image.parent)
        return image.parent
    elif defect == "anno_is_file":
        shutil.rmtree(clip / ANNO_DIR)
        (clip / ANNO_DIR).write_bytes(b"not a folder")
        return clip / ANNO_DIR
    elif defect == "image_is_folder":
        image.unlink()
        image.mkdir()
    elif defect == "huge_integer":  # valid JSON, but no float holds it
        _rewrite_annotation(clip, frame, {key: 10**400})
    elif defect in ("deep_json", "nested_json"):  # 100000 levels: past the parser; 100: past the limit
        depth = 100_000 if defect == "deep_json" else 100
        anno = json.loads(gzip.decompress(anno.read_bytes()))
        anno[key] = "@"
        text = json.dumps(anno).replace('"@"', "[" * depth + "]" * depth)
        _replace(clip / anno_file(frame), gzip.compress(text.encode(), mtime=0))
    elif defect == "huge_jpeg_header":  # a valid small JPEG whose frame header claims 30000x20000
        data = bytearray(image.read_bytes())
        sof = data.index(b"\xff\xc0")  # baseline start-of-frame: length (2), precision (1), height, width
        data[sof + 5 : sof + 9] = (20000).to_bytes(2, "big") + (30000).to_bytes(2, "big")
        _replace(image, bytes(data))
    else:
        raise ValueError(f"unknown defect {defect!r}; known: {', '.join(DEFECTS)}")
    return image if "jpeg" in defect or "image" in defect else anno

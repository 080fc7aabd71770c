"""Scanning one clip folder: every check that decides whether its samples can be trusted, done once.

:func:`scan_clip` reads what the samples use and nothing else -- the annotations of frames
``0 .. last sample frame + 20`` (the rest of a clip never reaches a sample), the teacher npz of each sample
frame, and each sample frame's camera JPEG, which it decodes completely at 1/8 scale (or, when a frame cache
is being written, at the model size). Any problem raises the :class:`~moedrive.data.bench2drive.errors.ClipError` that names it.
"""

from __future__ import annotations

import errno
import gzip
import json
import math
import os
import re
import stat
import sys
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from moedrive.data.bench2drive.cache import CacheSpec, ClipFrameWriter
from moedrive.data.bench2drive.camera import camera_folders, check_jpeg, open_camera_frames
from moedrive.data.bench2drive.clips import clip_subsets
from moedrive.data.bench2drive.errors import (
    BadValueError,
    ClipError,
    CorruptAnnotationError,
    CorruptImageError,
    CorruptJpegError,
    CorruptTeacherError,
    IncompleteClipError,
    MalformedClipError,
    MissingFrameError,
    MissingImageError,
    MissingKeyError,
    MissingTeacherError,
    TooFewFramesError,
)
from moedrive.data.bench2drive.layout import (
    ANNO_DIR,
    CAMERA_DIR,
    CLIP_MARKER,
    TEACHER_DIR,
    anno_file,
    clip_problem,
    image_file,
    teacher_file,
)
from moedrive.data.bench2drive.samples import (
    EGO_KEYS,
    FUTURE_FRAMES,
    FUTURE_KEYS,
    MIN_LENGTH,
    ClipTrack,
    SampleArrays,
    build_samples,
    clip_length,
    empty_samples,
    sample_frames,
)
from moedrive.data.bench2drive.stored import ScanOptions
from moedrive.types import TEACHER_FEATURE_DIM

_ANNO_NAME = re.compile(r"^(\d{5})\.json\.gz$")
TEACHER_ARRAY_SIZE = TEACHER_FEATURE_DIM + 2  # feature, value, action index
_FLOAT_MAX = int(sys.float_info.max)


@dataclass
class ClipScan:
    """Everything the index keeps about one good clip."""

    name: str
    scenario_type: str
    subsets: tuple[int, ...]
    n_annotations: int
    samples: SampleArrays
    teacher_feature: np.ndarray | None  # f32 [n, 1536]
    teacher_value: np.ndarray | None  # f32 [n, 1]
    image_stats: np.ndarray  # int64 [n, n_cameras, 2]: size and mtime (ns) of each sample's camera file(s)


MAX_JSON_DEPTH = 64
"""Deepest nesting of lists and objects an annotation may have (Bench2Drive's nest 5 deep)."""


def _os_problem(exc: OSError) -> str:
    """What an ``OSError`` says, in words (``[Errno 40] Too many levels of symbolic links`` -> a loop)."""
    if exc.errno == errno.ELOOP:
        return "a symlink loop (too many levels of symbolic links)"
    return exc.strerror or str(exc)


def _relative(clip_dir: Path, filename: object) -> str | None:
    if not isinstance(filename, (str, os.PathLike)):
        return None
    try:
        return Path(filename).relative_to(clip_dir).as_posix()
    except ValueError:
        return os.fspath(filename)


def check_clip_folder(clip: str, clip_dir: Path) -> None:
    """The clip path must be a folder that can be opened (not a symlink loop, not a file)."""
    try:
        st = os.stat(clip_dir)
    except OSError as exc:
        raise MalformedClipError(clip, f"cannot open the clip folder: {_os_problem(exc)}", path=".") from None
    if not stat.S_ISDIR(st.st_mode):
        raise MalformedClipError(clip, "the clip path is not a folder", path=".")


def count_annotations(clip: str, clip_dir: Path) -> int:
    """Number of annotation files, which must be numbered ``00000 .. N-1`` without gaps."""
    try:
        entries = {e.name: e for e in os.scandir(clip_dir / ANNO_DIR)}
    except FileNotFoundError:
        raise MissingFrameError(clip, "clip has no anno/ folder", path=ANNO_DIR) from None
    except NotADirectoryError:
        raise MalformedClipError(clip, "anno is a file, not a folder", path=ANNO_DIR) from None
    except PermissionError:
        raise
    except OSError as exc:
        raise MalformedClipError(clip, f"cannot list anno/: {_os_problem(exc)}", path=ANNO_DIR) from None
    found = sorted((int(m.group(1)), n) for n in entries if (m := _ANNO_NAME.match(n)))
    # a 0-byte annotation anywhere (also past the frames samples read) is a write that never finished
    empty = [frame for frame, name in found if entries[name].stat().st_size == 0]
    if empty:
        raise IncompleteClipError(
            clip,
            f"0-byte annotation (an interrupted write?); {len(empty)} in anno/",
            path=anno_file(empty[0]),
        )
    frames = [frame for frame, _ in found]
    for expected, frame in enumerate(frames):
        if frame != expected:
            raise MissingFrameError(clip, "gap in the annotation numbering", path=anno_file(expected))
    return len(frames)


def read_annotation(clip: str, clip_dir: Path, frame: int) -> dict:
    """One frame's annotation as a dict (truncated gzip, bad JSON or a non-object are named errors)."""
    rel = anno_file(frame)
    try:
        with gzip.open(clip_dir / rel, "rb") as f:
            anno = json.loads(f.read())
    except PermissionError:
        raise
    except IsADirectoryError:
        raise MalformedClipError(clip, "annotation path is a folder, not a file", path=rel) from None
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise MalformedClipError(clip, _os_problem(exc), path=rel) from None
        raise CorruptAnnotationError(clip, f"corrupt or truncated gzip: {exc}", path=rel) from None
    except (EOFError, zlib.error) as exc:
        raise CorruptAnnotationError(clip, f"corrupt or truncated gzip: {exc}", path=rel) from None
    except RecursionError:
        raise CorruptAnnotationError(
            clip, f"JSON nested deeper than the parser allows (limit {MAX_JSON_DEPTH})", path=rel
        ) from None
    except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError, an integer of more than 4300 digits
        raise CorruptAnnotationError(clip, f"not valid JSON: {exc}", path=rel) from None
    if not isinstance(anno, dict):
        raise CorruptAnnotationError(
            clip, f"annotation is a JSON {type(anno).__name__}, not an object", path=rel
        )
    depth = json_depth(anno, MAX_JSON_DEPTH)
    if depth > MAX_JSON_DEPTH:
        raise CorruptAnnotationError(
            clip, f"JSON nested more than {MAX_JSON_DEPTH} levels deep", path=rel, value=f">{MAX_JSON_DEPTH}"
        )
    return anno


def json_depth(value: object, limit: int) -> int:
    """Nesting depth of lists and objects in a parsed JSON value (a scalar is 0), counted up to ``limit + 1``
    (no recursion: safe on any depth)."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        item, depth = stack.pop()
        children = item.values() if isinstance(item, dict) else item if isinstance(item, list) else None
        if children is None:
            continue
        deepest = max(deepest, depth)
        if deepest > limit:
            return deepest
        stack.extend((child, depth + 1) for child in children if isinstance(child, (dict, list)))
    return deepest


def _number(clip: str, anno: dict, frame: int, key: str) -> object:
    try:
        value = anno[key]
    except KeyError:
        raise MissingKeyError(
            clip, "annotation lacks a key the samples need", path=anno_file(frame), key=key
        ) from None
    if key != "next_command" and (isinstance(value, bool) or not isinstance(value, (int, float))):
        raise BadValueError(clip, "value is not a number", path=anno_file(frame), key=key, value=value)
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) > _FLOAT_MAX:
        raise BadValueError(
            clip,
            "integer outside float range",
            path=anno_file(frame),
            key=key,
            value=f"~1e{int(math.log10(abs(value)))}",
        )
    return value


def read_track(clip: str, clip_dir: Path, n_samples: int) -> ClipTrack:
    """The annotation values of ``n_samples`` sample frames and their future waypoint frames."""
    columns: dict[str, list[object]] = {key: [] for key in EGO_KEYS}
    for frame in range(n_samples + FUTURE_FRAMES):
        anno = read_annotation(clip, clip_dir, frame)
        for key in EGO_KEYS if frame < n_samples else FUTURE_KEYS:
            columns[key].append(_number(clip, anno, frame, key))
    as_float = {k: np.asarray(v, dtype=np.float64) for k, v in columns.items() if k != "next_command"}
    return ClipTrack(command=columns["next_command"], **as_float)


def read_teacher(clip: str, clip_dir: Path, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Teacher feature ``[n, 1536]`` and value ``[n, 1]`` of each sample frame (npz ``i`` for frame ``i``)."""
    if len(frames) and not (clip_dir / TEACHER_DIR).is_dir():
        raise MissingTeacherError(
            clip,
            "clip has no expert_assessment/ folder (set teacher: false to train without distillation)",
            path=TEACHER_DIR,
        )
    feature = np.empty((len(frames), TEACHER_FEATURE_DIM), dtype=np.float32)
    value = np.empty((len(frames), 1), dtype=np.float32)
    for row, frame in enumerate(frames):
        rel = teacher_file(int(frame))
        try:
            with np.load(clip_dir / rel, allow_pickle=False) as npz:
                array = npz["arr_0"]
        except FileNotFoundError:
            raise MissingTeacherError(clip, "sample frame has no teacher output", path=rel) from None
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
            raise CorruptTeacherError(clip, f"cannot read arr_0: {exc}", path=rel) from None
        if array.shape != (TEACHER_ARRAY_SIZE,) or array.dtype.kind not in "fiu":
            raise CorruptTeacherError(
                clip,
                f"arr_0 must be {TEACHER_ARRAY_SIZE} numbers (feature, value, action)",
                path=rel,
                key="arr_0",
                value=f"{array.dtype}{list(array.shape)}",
            )
        if not np.all(np.isfinite(array[: TEACHER_FEATURE_DIM + 1])):
            raise CorruptTeacherError(clip, "teacher feature/value is not finite", path=rel, key="arr_0")
        feature[row] = array[:TEACHER_FEATURE_DIM]
        value[row, 0] = array[TEACHER_FEATURE_DIM]
    return feature, value


def _camera_listing(clip: str, clip_dir: Path, folder: str) -> set[str]:
    """The file names of one camera folder; a 0-byte file anywhere in it is an interrupted write."""
    rel_dir = f"{CAMERA_DIR}/{folder}"
    names, empty = set(), []
    try:
        with os.scandir(clip_dir / rel_dir) as entries:
            for entry in entries:
                if not entry.is_file():  # a folder, a looping or dangling link: named if a sample needs it
                    continue
                names.add(entry.name)
                if entry.stat().st_size == 0:
                    empty.append(entry.name)
    except FileNotFoundError:
        raise MissingImageError(clip, f"clip has no {rel_dir}/ folder", path=rel_dir) from None
    except NotADirectoryError:
        raise MalformedClipError(clip, f"{rel_dir} is a file, not a folder", path=rel_dir) from None
    except PermissionError:
        raise
    except OSError as exc:
        raise MalformedClipError(clip, f"cannot list {rel_dir}/: {_os_problem(exc)}", path=rel_dir) from None
    empty.sort()
    if empty:
        raise IncompleteClipError(
            clip,
            f"0-byte camera file (an interrupted write?); {len(empty)} in the folder",
            path=f"{rel_dir}/{empty[0]}",
        )
    return names


def check_images(
    clip: str, clip_dir: Path, camera: str, frames: np.ndarray, cache: CacheSpec | None
) -> np.ndarray:
    """Decode every sample frame's JPEG(s); with ``cache``, stream them resized and re-encoded into the frame
    cache (one frame in memory at a time, see :mod:`moedrive.data.bench2drive.cache`).

    Returns:
        ``int64 [n_frames, n_cameras, 2]``: size (bytes) and modification time (ns) of each file read, so the
        dataset can tell when a file changed after indexing (``camera_folders(camera)`` order).
    """
    folders = camera_folders(camera)
    stats = np.zeros((len(frames), len(folders), 2), dtype=np.int64)
    if not len(frames):
        return stats
    listings = [_camera_listing(clip, clip_dir, folder) for folder in folders]
    writer = None if cache is None else ClipFrameWriter(cache, clip)
    try:
        for row, frame in enumerate(frames):
            rels = [image_file(folder, int(frame)) for folder in folders]
            for k, (rel, listing) in enumerate(zip(rels, listings, strict=True)):
                if rel.rsplit("/", 1)[1] not in listing:
                    if os.path.lexists(clip_dir / rel):  # a folder, a symlink loop, a dangling link
                        what = "a folder" if os.path.isdir(clip_dir / rel) else "not a readable file"
                        raise MalformedClipError(clip, f"sample frame's image path is {what}", path=rel)
                    raise MissingImageError(clip, "sample frame has no camera image", path=rel)
                st = os.stat(clip_dir / rel)
                stats[row, k] = (st.st_size, st.st_mtime_ns)
            rel = rels[0]
            try:
                if writer is None:
                    sizes = set()
                    for rel in rels:
                        sizes.add(check_jpeg(clip_dir / rel))
                    if len(sizes) > 1:  # the three frames of tcp_three must stitch
                        raise ValueError(f"the cameras' frames differ in size: {sorted(sizes)}")
                else:
                    image = open_camera_frames([clip_dir / r for r in rels], cache.image_size, cache.crop)
                    writer.add(image, int(frame), int(stats[row, :, 0].sum()))
            except CorruptJpegError as exc:
                raise CorruptImageError(clip, str(exc).split(": ", 1)[-1], path=rel) from None
            except ValueError as exc:  # a crop that does not fit this camera's frames, or unequal frames
                raise CorruptImageError(clip, str(exc), path=rel) from None
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    if writer is not None:
        writer.close()
    return stats


def check_recording(clip: str, clip_dir: Path, scenario_table: str) -> None:
    """A clip of the embedded recorder (``scenario_table: embedded``, or any folder holding its marker) must be
    a finished recording: ``recording.json`` present and matching every file's size (the recorder writes it
    last, see :func:`moedrive.data.bench2drive.layout.clip_problem`). Bench2Drive's own clips carry no marker."""
    if scenario_table != "embedded" and not (clip_dir / CLIP_MARKER).exists():
        return
    problem = clip_problem(clip_dir)
    if problem is not None:
        raise IncompleteClipError(clip, f"not a finished recording: {problem}", path=CLIP_MARKER)


def scan_clip(clip_dir: Path, options: ScanOptions, cache: CacheSpec | None = None) -> ClipScan:
    """Check one clip and compute its samples.

    Raises:
        ClipError: the subclass naming the first problem found.
    """
    clip = clip_dir.name
    scenario_type, subsets = clip_subsets(clip, options.scenario_table)
    check_clip_folder(clip, clip_dir)
    check_recording(clip, clip_dir, options.scenario_table)
    n_annotations = count_annotations(clip, clip_dir)
    length = clip_length(n_annotations)
    if length < MIN_LENGTH:
        raise TooFewFramesError(
            clip,
            f"{n_annotations} annotations give length {length} < {MIN_LENGTH}",
            path=ANNO_DIR,
            value=n_annotations,
        )
    n_samples = len(sample_frames(length))
    if n_samples:
        samples = build_samples(clip, read_track(clip, clip_dir, n_samples), options.nan_heading)
    else:  # 21 <= length < 26: kept, as GEMINUS keeps it, but it gives no sample and nothing of it is read
        samples = empty_samples()
    feature = value = None
    if options.teacher:
        feature, value = read_teacher(clip, clip_dir, samples.frames)
    stats = check_images(clip, clip_dir, options.camera, samples.frames, cache)
    return ClipScan(clip, scenario_type, subsets, n_annotations, samples, feature, value, stats)


def scan_clip_or_error(clip_dir: str, options: ScanOptions, cache: CacheSpec | None) -> ClipScan | ClipError:
    """:func:`scan_clip` for a worker pool: a clip problem comes back as a value, anything else raises."""
    path = Path(clip_dir)
    try:
        return scan_clip(path, options, cache)
    except ClipError as exc:
        return exc
    except PermissionError:
        raise  # the data tree is not ours to read: not one bad clip
    except OSError as exc:  # any other file-system refusal inside one clip: that clip is skipped, named
        rel = _relative(path, exc.filename)
        return MalformedClipError(path.name, f"cannot read: {_os_problem(exc)}", path=rel)

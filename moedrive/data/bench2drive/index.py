"""The sample index: scanned once, stored in a safe format, reused by every training run.

Layout in ``index_dir`` (by default the data root)::

    bench2drive_index/meta.json    options, fingerprint, clips (name, type, subsets, rows), skipped clips
    bench2drive_index/<array>.npy  one row per sample: clip, frame, speed, target_point, command,
                                   waypoints, teacher_feature, teacher_value (plain .npy, no pickle)
    bench2drive_cache/<variant>/       optional resized frames (see :mod:`moedrive.data.bench2drive.cache`)
    index_summary.json                 clip and sample counts per subset and split, skipped clips with reasons

The index's types and its reader (``StoredIndex``, ``ScanOptions``, ``load_index``) are in
:mod:`moedrive.data.bench2drive.stored`; this module builds it. Nothing is pickled. Loading reads ``meta.json`` and the arrays and stats the clip folders (no annotation is
reopened); an index whose options, format version or folder fingerprint differ is rebuilt. ``meta.json`` records
the sha256 of every array file and of its own content (``hashes``, ``meta_sha256``); loading checks them, and an
index whose bytes changed after they were written is rebuilt with one warning naming the file.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import shutil
from collections import Counter
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from moedrive.data.bench2drive.archives import sha256_of
from moedrive.data.bench2drive.cache import (
    DEFAULT_FORMAT,
    DEFAULT_QUALITY,
    CacheSpec,
    prepare_cache,
    write_cache_meta,
)
from moedrive.data.bench2drive.camera import camera_folders
from moedrive.data.bench2drive.clips import (
    INDEX_DIRNAME,
    SUMMARY_FILENAME,
    list_clip_dirs,
    resolve_val_clips,
    tree_fingerprint,
)
from moedrive.data.bench2drive.errors import (
    ClipError,
    ConfigError,
    IndexFormatError,
    IndexIntegrityError,
    NanHeadingError,
)
from moedrive.data.bench2drive.layout import anno_file
from moedrive.data.bench2drive.scan import ClipScan, scan_clip_or_error
from moedrive.data.bench2drive.stored import (
    INDEX_VERSION,
    TEACHER_ARRAYS,
    ScanOptions,
    StoredIndex,
    load_index,
    meta_digest,
)
from moedrive.data.bench2drive.summary import summarize, write_summary
from moedrive.runs import atomic_write_text
from moedrive.types import TEACHER_FEATURE_DIM

log = logging.getLogger(__name__)


def _write_npy(path: Path, array: np.ndarray) -> None:
    with open(path, "wb") as f:
        np.save(f, np.ascontiguousarray(array), allow_pickle=False)
        f.flush()
        os.fsync(f.fileno())


def _atomic_write_json(path: Path, payload: dict[str, Any]) -> None:
    """Temp file in the same folder, flushed to disk, then renamed: never half a file."""
    atomic_write_text(path, json.dumps(payload, indent=1))


@contextlib.contextmanager
def _build_lock(index_dir: Path) -> Iterator[None]:
    """Serialise index builds (e.g. several DDP ranks constructing the dataset at once)."""
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock
        yield
        return
    try:
        index_dir.mkdir(parents=True, exist_ok=True)
        handle = open(index_dir / f"{INDEX_DIRNAME}.lock", "a")  # noqa: SIM115 - held for the block
    except OSError:  # read-only data folder: loading needs no lock, building will fail with its own message
        yield
        return
    with handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _scan_all(
    root: Path,
    names: list[str],
    options: ScanOptions,
    cache: CacheSpec | None,
    workers: int,
    strict: bool,
    progress: bool | None,
) -> tuple[list[ClipScan], list[ClipError]]:
    good: list[ClipScan] = []
    bad: list[ClipError] = []
    paths = [str(root / n) for n in names]
    bar = tqdm(
        total=len(paths),
        desc="scanning clips",
        unit="clip",
        disable=None if progress is None else not progress,
    )
    pool = ProcessPoolExecutor(max_workers=workers) if workers > 0 else None
    try:
        results = (
            pool.map(scan_clip_or_error, paths, [options] * len(paths), [cache] * len(paths))
            if pool is not None
            else (scan_clip_or_error(p, options, cache) for p in paths)
        )
        for result in results:
            bar.update(1)
            if strict and not isinstance(result, ClipError) and result.samples.zeroed_heading_frames:
                frames = result.samples.zeroed_heading_frames
                raise NanHeadingError(
                    result.name,
                    f"heading is NaN at {len(frames)} sample frame(s) (without --strict it is treated as 0, "
                    "as TCP's loader does, and counted in the summary)",
                    path=anno_file(frames[0]),
                    key="theta",
                    value=float("nan"),
                )
            if isinstance(result, ClipError):
                if strict:
                    raise result
                bad.append(result)
            else:
                good.append(result)
    finally:
        bar.close()
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
    return good, bad


def _write_index(directory: Path, meta: dict[str, Any], scans: list[ClipScan], teacher: bool) -> None:
    """Write arrays, then meta.json, into a fresh folder and swap it in: no reader sees half an index."""
    tmp = directory.with_name(f"{directory.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        _write_index_files(tmp, meta, scans, teacher)
    except BaseException:  # a full disk, a kill: the previous index stays as it was
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = directory.with_name(f"{directory.name}.old-{os.getpid()}")
    if directory.exists():
        os.replace(directory, old)
    os.replace(tmp, directory)
    shutil.rmtree(old, ignore_errors=True)


def _write_index_files(tmp: Path, meta: dict[str, Any], scans: list[ClipScan], teacher: bool) -> None:
    n = meta["n_samples"]
    columns = {
        "clip": (np.int32, (), [np.full(len(s.samples.frames), k, np.int32) for k, s in enumerate(scans)]),
        "frame": (np.int32, (), [s.samples.frames for s in scans]),
        "speed": (np.float32, (), [s.samples.speed for s in scans]),
        "target_point": (np.float32, (2,), [s.samples.target_point for s in scans]),
        "command": (np.int8, (), [s.samples.command for s in scans]),
        "waypoints": (np.float32, (4, 2), [s.samples.waypoints for s in scans]),
        "image_stats": (np.int64, (meta["n_cameras"], 2), [s.image_stats for s in scans]),
    }
    for name, (dtype, shape, parts) in columns.items():
        _write_npy(
            tmp / f"{name}.npy",
            np.concatenate(parts).astype(dtype) if parts else np.zeros((0, *shape), dtype),
        )
    if teacher:
        for name, width in (("teacher_feature", TEACHER_FEATURE_DIM), ("teacher_value", 1)):
            out = np.lib.format.open_memmap(
                tmp / f"{name}.npy", mode="w+", dtype=np.float32, shape=(n, width)
            )
            row = 0
            for s in scans:
                block = getattr(s, name)
                out[row : row + len(block)] = block
                row += len(block)
            out.flush()
            del out
    names = [*columns, *(TEACHER_ARRAYS if teacher else ())]
    meta["hashes"] = {f"{name}.npy": sha256_of(tmp / f"{name}.npy") for name in names}
    meta["meta_sha256"] = meta_digest(meta)
    _atomic_write_json(tmp / "meta.json", meta)


def _build(
    root: Path,
    index_dir: Path,
    options: ScanOptions,
    *,
    strict: bool,
    workers: int,
    progress: bool | None,
    cache_size: tuple[int, int] | None,
    cache_crop: tuple[int, int, int, int] | None,
    val_clips: Any,
    cache_dir: str | os.PathLike[str] | None = None,
    cache_format: str = DEFAULT_FORMAT,
    cache_quality: int = DEFAULT_QUALITY,
) -> tuple[StoredIndex, dict[str, Any]]:
    val_names, val_source = resolve_val_clips(val_clips)
    names = list_clip_dirs(root)
    fingerprint = tree_fingerprint(root, names, options.camera)
    cache = None
    if cache_size is not None:
        cache = prepare_cache(
            root,
            index_dir,
            options.camera,
            cache_size,
            cache_crop,
            cache_dir=cache_dir,
            fmt=cache_format,
            quality=cache_quality,
        )
    good, bad = _scan_all(root, names, options, cache, workers, strict, progress)
    clips, start = [], 0
    for scan in good:
        n = len(scan.samples.frames)
        clips.append(
            {
                "name": scan.name,
                "type": scan.scenario_type,
                "subsets": list(scan.subsets),
                "start": start,
                "n_samples": n,
                "n_annotations": scan.n_annotations,
            }
        )
        start += n
    files = hashlib.sha256(b"".join(np.ascontiguousarray(s.image_stats).tobytes() for s in good))
    identity = json.dumps(
        [
            fingerprint,
            asdict(options),
            INDEX_VERSION,
            [(c["name"], c["n_samples"]) for c in clips],
            files.hexdigest(),  # a camera file rewritten in place gives another build (and cache) id
        ]
    )
    meta = {
        "version": INDEX_VERSION,
        "options": asdict(options),
        "fingerprint": fingerprint,
        "build_id": hashlib.sha256(identity.encode()).hexdigest()[:16],
        "root": str(root),
        "n_samples": start,
        "n_cameras": len(camera_folders(options.camera)),
        "clips": clips,
        "skipped": [e.to_json() for e in bad],
        "zeroed_headings": [
            {"clip": s.name, "frames": s.samples.zeroed_heading_frames}
            for s in good
            if s.samples.zeroed_heading_frames
        ],
    }
    try:
        _write_index(index_dir / INDEX_DIRNAME, meta, good, options.teacher)
    except OSError as exc:  # read-only folder, full disk, quota: the previous index (if any) is untouched
        raise ConfigError(
            f"cannot write the index into {index_dir} ({exc.strerror or exc}); the previous index is "
            "unchanged; free space or choose another index_dir / --out"
        ) from exc
    index = load_index(index_dir, verify=False)  # just written and hashed
    if cache is not None:
        write_cache_meta(
            Path(cache.directory), index, cache.image_size, cache.crop, cache.format, cache.quality
        )
    summary = summarize(index, val_names, val_source)
    write_summary(index_dir, summary)
    if bad:
        reasons = Counter(e.reason for e in bad)
        log.warning(
            "skipped %d of %d clips (%s); details in %s",
            len(bad),
            len(names),
            ", ".join(f"{r} {n}" for r, n in sorted(reasons.items())),
            index_dir / SUMMARY_FILENAME,
        )
    return index, summary


def build_index(
    root: str | os.PathLike[str],
    index_dir: str | os.PathLike[str] | None = None,
    options: ScanOptions | None = None,
    *,
    strict: bool = False,
    workers: int = 0,
    progress: bool | None = None,
    cache_size: tuple[int, int] | None = None,
    cache_crop: tuple[int, int, int, int] | None = None,
    val_clips: Any = None,
    cache_dir: str | os.PathLike[str] | None = None,
    cache_format: str = DEFAULT_FORMAT,
    cache_quality: int = DEFAULT_QUALITY,
) -> tuple[StoredIndex, dict[str, Any]]:
    """Scan every clip under ``root`` and write the index (always rescans).

    Args:
        root: folder of clip folders.
        index_dir: where to write (default ``root``).
        options: what to check (camera, teacher targets, scenario table, NaN-heading handling).
        strict: raise the first clip problem instead of skipping and counting the clip.
        workers: scan processes (0: scan in this process).
        progress: tqdm bar; ``None`` shows it only on a terminal.
        cache_size: ``(H, W)``: also write every sample frame resized to this size (the frame cache).
        cache_crop: crop applied before the cache's resize.
        cache_dir: base folder of the frame cache (default ``$XDG_CACHE_HOME/moedrive``, see ``cache.py``).
        cache_format, cache_quality: how the cached frames are encoded (``jpeg`` at quality 90 by default).
        val_clips: validation clips for the summary's split counts (see :func:`resolve_val_clips`).

    Returns:
        The loaded index and the summary written to ``index_summary.json``.

    Raises:
        ClipError: with ``strict``, the first bad clip (in name order).
    """
    root_path, index_path = _check_root(root), Path(index_dir if index_dir is not None else root)
    with _build_lock(index_path):
        return _build(
            root_path,
            index_path,
            options or ScanOptions(),
            strict=strict,
            workers=workers,
            progress=progress,
            cache_size=cache_size,
            cache_crop=cache_crop,
            val_clips=val_clips,
            cache_dir=cache_dir,
            cache_format=cache_format,
            cache_quality=cache_quality,
        )


def ensure_index(
    root: str | os.PathLike[str],
    index_dir: str | os.PathLike[str] | None = None,
    options: ScanOptions | None = None,
    *,
    workers: int | None = None,
    val_clips: Any = None,
) -> StoredIndex:
    """The index for ``root`` and ``options``: loaded when current, else (re)built, logging why."""
    root_path, index_path = _check_root(root), Path(index_dir if index_dir is not None else root)
    options = options or ScanOptions()
    with _build_lock(index_path):
        try:
            index = load_index(index_path)
            problem = index.staleness(root_path, options)
        except IndexIntegrityError as exc:
            log.warning("%s: rebuilding the index", exc)
            problem = "its files failed their content check"
        except IndexFormatError as exc:
            problem = str(exc)
        if problem is None:
            return index
        n_workers = min(8, os.cpu_count() or 1) if workers is None else workers
        log.info("building the Bench2Drive index in %s (%s) with %d workers", index_path, problem, n_workers)
        index, _ = _build(
            root_path,
            index_path,
            options,
            strict=False,
            workers=n_workers,
            progress=None,
            cache_size=None,
            cache_crop=None,
            val_clips=val_clips,
        )
        return index


def _check_root(root: str | os.PathLike[str]) -> Path:
    path = Path(root).expanduser()
    if not path.is_dir():
        raise ConfigError(f"Bench2Drive root {str(path)!r} is not a folder (it should hold the clip folders)")
    return path.resolve()

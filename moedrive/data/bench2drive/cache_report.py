"""What ``moedrive data index --cache`` prints about the frame cache it built (torch-free: reads through
:class:`~moedrive.data.bench2drive.cache.FrameCache`).

:func:`cache_read_report`: the cache's size against the source JPEGs, its build time and the read speed of one
worker (:func:`measure_cache_reads`: the cache's entries against decoding and resizing the source JPEGs, samples
per second and per CPU-second). The loader benchmark (``moedrive bench``'s ``loader`` and ``cache`` suites) is
:mod:`moedrive.bench.loader_timing`.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from moedrive.data.bench2drive.camera import chw_array, open_camera_jpeg


def sample_rates(samples: int, seconds: float, cpu: float | None) -> dict[str, Any]:
    """Samples per second (wall) and per CPU-second (``None`` when no CPU time was read) of one timed pass."""
    return {
        "samples_per_s": samples / seconds,
        "samples_per_cpu_s": None if not cpu else samples / cpu,
        "samples": samples,
        "seconds": seconds,
        "cpu_seconds": cpu,
    }


def measure_cache_reads(
    root: str | os.PathLike[str],
    index_dir: str | os.PathLike[str] | None,
    image_size: Sequence[int],
    crop: Sequence[int] | None,
    cache_dir: str | os.PathLike[str] | None,
    n: int,
) -> dict[str, Any]:
    """One process reads ``n`` samples (spread over the index) from the frame cache, then decodes and resizes
    their source JPEGs: samples per second and per CPU-second of each (what one loader worker achieves)."""
    from moedrive.data.bench2drive.cache import FrameCache
    from moedrive.data.bench2drive.clips import CAMERA_DIR
    from moedrive.data.bench2drive.index import load_index

    index = load_index(index_dir if index_dir is not None else root)
    cache = FrameCache.open(index, image_size, crop, cache_dir=cache_dir)
    if cache is None:
        raise ValueError(f"the frame cache of {root} was not found after building it")
    total = index.n_samples
    rows = [(k * total) // max(1, n) for k in range(min(n, total))] if total else []
    clip_of = np.searchsorted(cache.clip_starts, np.asarray(rows, dtype=np.int64), side="right") - 1
    out = np.empty((3, *cache.shape), dtype=np.uint8)
    root_path = Path(index.meta.get("root") or root)
    results = {}
    for what in ("cache", "jpeg"):
        if not rows:
            break
        start, cpu0 = time.perf_counter(), time.process_time()
        for row, clip in zip(rows, clip_of):
            clip = int(clip)
            if what == "cache":
                cache.read_into(clip, row - int(cache.clip_starts[clip]), out)
            else:
                frame = int(cache.entries[row][4])
                path = (
                    root_path
                    / cache.clip_names[clip]
                    / CAMERA_DIR
                    / index.options.camera
                    / f"{frame:05d}.jpg"
                )
                chw_array(open_camera_jpeg(path, image_size, crop), out)
        results[what] = sample_rates(len(rows), time.perf_counter() - start, time.process_time() - cpu0)
    cache.close()
    return results


def cache_read_report(
    directory: Path,
    root: str | os.PathLike[str],
    index_dir: str | os.PathLike[str] | None,
    n: int,
    *,
    build_seconds: float,
    cache_dir: str | os.PathLike[str] | None = None,
) -> list[str]:
    """The lines ``moedrive data index --cache`` prints about the cache it built."""
    meta = json.loads((Path(directory) / "meta.json").read_text(encoding="utf-8"))
    n_samples = max(1, int(meta["n_samples"]))
    size, source = int(meta["bytes"]), int(meta["source_jpeg_bytes"])
    fmt = meta["format"] + (f" q{meta['quality']}" if meta["format"] == "jpeg" else "")
    h, w = meta["image_size"]
    lines = [
        f"frame cache: {directory}",
        f"  {meta['n_samples']} samples at {h}x{w}, {fmt}: {size / 1e6:.1f} MB, {size / n_samples / 1e3:.1f} kB a "
        f"sample; source JPEGs {source / n_samples / 1e3:.1f} kB a sample "
        f"(cache / source = {size / max(1, source):.2f})",
        f"  built in {build_seconds:.1f} s (scan + cache)",
    ]
    if n > 0 and meta["n_samples"]:
        reads = measure_cache_reads(root, index_dir, meta["image_size"], meta["crop"], cache_dir, n)
        c, j = reads["cache"], reads["jpeg"]
        lines.append(
            f"  one worker reads {c['samples_per_s']:.0f} samples/s from the cache "
            f"({c['samples_per_cpu_s']:.0f} per CPU-second), {j['samples_per_s']:.0f} samples/s decoding the "
            f"JPEGs ({j['samples_per_cpu_s']:.0f} per CPU-second): x{c['samples_per_cpu_s'] / j['samples_per_cpu_s']:.1f}"
            f" over {c['samples']} samples"
        )
    return lines

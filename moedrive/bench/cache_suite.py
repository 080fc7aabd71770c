"""The frame-cache benchmark: formats compared, the chosen one's loader against its own decode bound, worker memory.

On generated clips with photo-like textured 1600x900 source JPEGs (:mod:`moedrive.bench.textured_clips`):

- ``cache-format`` rows: every format of :data:`~moedrive.data.bench2drive.cache.CACHE_FORMATS` (and JPEG at two
  qualities) encoding the same resized 256x900 frames: bytes per sample against the source JPEG's, and decode
  speed per worker (samples per CPU-second, one process) against decoding + resizing the source JPEG;
- ``cache`` rows: a real cache built by ``build_index`` in the default format (``bytes`` against the source JPEGs;
  the ``cache_bytes_vs_jpeg_bytes`` target), the training loader reading it against the bare read + check +
  decode of the same entries with the same workers (``cache_loader_vs_decode_bound``; interleaved rounds, CPU
  time of every process involved, see :mod:`moedrive.bench.loader_timing`), and the peak RSS of a fresh
  process doing one loader worker's job at 256x900 (``cache_worker_rss_mb``).
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from moedrive.bench.loader_suite import loader_vs_decode
from moedrive.bench.rows import Log, Row, Settings

_WORKER_PROBE = """
import json, sys
from torch.utils.data import DataLoader
from moedrive.bench.cache_suite import worker_memory
from moedrive.data.slots import loader_collate
from moedrive.data.bench2drive.dataset import build_bench2drive_dataset
cfg = json.loads(sys.argv[1])
root, batch, batches = cfg.pop("root"), cfg.pop("batch"), cfg.pop("batches")
dataset = build_bench2drive_dataset({"root": root, **cfg}, "train")
indices = [k % len(dataset) for k in range(batch * batches)]
loader = DataLoader(dataset, batch_size=batch, sampler=indices, num_workers=1, collate_fn=loader_collate(1))
it = iter(loader)
pid = it._workers[0].pid
peak = {"uss_mb": 0.0, "rss_mb": 0.0}
n = 0
for b in it:
    n += b["image"].shape[0]
    now = worker_memory(pid)
    peak = {k: max(peak[k], now[k]) for k in peak}
print("PROBE" + json.dumps({**peak, "source": "frame cache" if dataset._cache else "jpeg", "samples": n}))
"""


def worker_memory(pid: int) -> dict[str, float]:
    """Resident memory of process ``pid`` in MB: ``rss_mb`` (all resident pages, shared library pages included)
    and ``uss_mb`` (its private pages: what this process alone costs; ``/proc/<pid>/smaps_rollup``)."""
    values: dict[str, float] = {}
    with open(f"/proc/{pid}/smaps_rollup") as f:
        for line in f:
            parts = line.split()
            if len(parts) >= 2 and parts[0].endswith(":") and parts[1].isdigit():
                values[parts[0][:-1]] = int(parts[1]) / 1024
    return {
        "rss_mb": values.get("Rss", 0.0),
        "uss_mb": values.get("Private_Clean", 0.0) + values.get("Private_Dirty", 0.0),
    }


def worker_rss_mb(root: str, cfg: dict[str, Any], batch: int, batches: int) -> dict[str, Any]:
    """Peak memory of a real loader worker (forked by ``DataLoader`` from a fresh process that holds only torch
    and the dataset), sampled after every batch: ``uss_mb`` (private) and ``rss_mb`` (with shared pages)."""
    payload = json.dumps({"root": root, "batch": batch, "batches": batches, **cfg})
    result = subprocess.run(
        [sys.executable, "-c", _WORKER_PROBE, payload], capture_output=True, text=True, timeout=600
    )
    lines = [line for line in result.stdout.splitlines() if line.startswith("PROBE")]
    if not lines:
        raise RuntimeError(f"worker memory probe failed: {result.stderr[-1500:]}")
    return json.loads(lines[-1][5:])


def _format_rows(frames: list[Any], source_bytes: float, source_rate: float, settings: Settings) -> list[Row]:
    from moedrive.data.bench2drive.cache import decode_frame, encode_frame

    rows = []
    shape = (frames[0].size[1], frames[0].size[0])
    variants = [("jpeg", 90), ("jpeg", 95), ("raw", 0), ("png", 0), ("webp", 0)]
    if settings.quick:
        variants = [("jpeg", 90), ("raw", 0)]
    out = np.empty((3, *shape), dtype=np.uint8)
    for fmt, quality in variants:
        t0 = time.process_time()
        blobs = [encode_frame(f, fmt, quality) for f in frames]
        encode_s = (time.process_time() - t0) / len(frames)
        rates = []
        for _ in range(3):
            t0 = time.process_time()
            for b in blobs:
                decode_frame(b, fmt, shape, out)
            rates.append(len(blobs) / max(time.process_time() - t0, 1e-9))
        rate = statistics.median(rates)
        size = float(np.mean([len(b) for b in blobs]))
        name = f"{fmt} q{quality}" if fmt == "jpeg" else fmt
        rows.append(
            Row(
                "cache-format",
                f"{shape[0]}x{shape[1]}",
                None,
                name,
                "source jpeg",
                size / 1e3,
                source_bytes / 1e3,
                "kB/sample",
                size / source_bytes,
                None,
                f"decode {rate:.0f} samples/CPU-s per worker (source JPEG decode+resize {source_rate:.0f}: "
                f"x{rate / source_rate:.1f}); encode {1e3 * encode_s:.1f} ms",
            )
        )
    return rows


def cache_suite(settings: Settings, log: Log) -> list[Row]:
    from moedrive.bench.setups import PAPER
    from moedrive.bench.textured_clips import SOURCE_QUALITY, write_textured_clips
    from moedrive.data.bench2drive.cache import DEFAULT_FORMAT, DEFAULT_QUALITY, cache_directory
    from moedrive.data.bench2drive.camera import open_camera_jpeg
    from moedrive.data.bench2drive.dataset import Bench2DriveConfig
    from moedrive.data.bench2drive.index import build_index
    from moedrive.subsets import SCENARIO_TYPE_SUBSETS
    from moedrive.training.datamodule import auto_workers

    workers = auto_workers()
    size = tuple(PAPER.image_size)
    src_h, src_w = settings.cache_source_size
    n_frames = settings.cache_frames
    rows: list[Row] = []
    with tempfile.TemporaryDirectory(prefix="moedrive-bench-cache-") as tmp:
        root = Path(tmp) / "root"
        types = sorted(SCENARIO_TYPE_SUBSETS)
        names = [
            f"{types[k % len(types)]}_Town05_Route{3000 + k}_Weather1" for k in range(settings.cache_clips)
        ]
        log(
            f"cache: writing {len(names)} clips x {n_frames - 26} textured {src_h}x{src_w} JPEGs "
            f"(quality {SOURCE_QUALITY})"
        )
        source_total = write_textured_clips(root, names, n_frames, (src_h, src_w), seed=settings.seed)
        n_samples = len(names) * (n_frames - 26)
        source_bytes = source_total / n_samples

        # formats, on the same resized frames
        paths = sorted(root.glob("*/camera/rgb_front/*.jpg"))[: settings.cache_format_frames]
        t0 = time.process_time()
        frames = [open_camera_jpeg(p, size) for p in paths]
        source_rate = len(paths) / max(time.process_time() - t0, 1e-9)
        log(f"cache: formats compared on {len(frames)} frames resized to {size[0]}x{size[1]}")
        rows += _format_rows(frames, source_bytes, source_rate, settings)
        del frames

        # the default format, built the way `moedrive data index --cache` builds it
        cache_dir = Path(tmp) / "cache"
        cfg = {"image_size": list(size), "cache_dir": str(cache_dir), "index_workers": 0}
        options = Bench2DriveConfig.from_dict({"root": str(root), **cfg}).scan_options
        log(f"cache: building the {DEFAULT_FORMAT} cache ({n_samples} samples)")
        t0 = time.perf_counter()
        index, _ = build_index(
            root, options=options, workers=workers, progress=False, cache_size=size, cache_dir=cache_dir
        )
        build_s = time.perf_counter() - t0
        directory = cache_directory(
            index.index_dir, options.camera, size, None, root=root, cache_dir=cache_dir
        )
        meta = json.loads((directory / "meta.json").read_text())
        cache_bytes = meta["bytes"] / meta["n_samples"]
        rows.append(
            Row(
                "cache",
                f"{DEFAULT_FORMAT} q{DEFAULT_QUALITY} {size[0]}x{size[1]}",
                None,
                "bytes",
                "source jpeg",
                cache_bytes / 1e3,
                meta["source_jpeg_bytes"] / meta["n_samples"] / 1e3,
                "kB/sample",
                meta["bytes"] / meta["source_jpeg_bytes"],
                None,
                f"{n_samples} samples, {src_h}x{src_w} q{SOURCE_QUALITY} sources; index + cache built in "
                f"{build_s:.1f} s with {workers} worker(s)",
            )
        )

        # loader from the cache vs the decode bound of the cache's own format (same workers, CPU time)
        log(f"cache loader vs decode bound: {settings.cache_rounds} interleaved rounds")
        rows.append(
            loader_vs_decode(
                settings, log, str(root), cfg, workers, rounds=settings.cache_rounds, suite="cache",
                setup=f"{DEFAULT_FORMAT} {size[0]}x{size[1]}", describe=f"{workers} worker(s)", source="cache",
            )
        )  # fmt: skip

        log("cache: memory of one loader worker at 256x900 (sampled after every batch)")
        probe = worker_rss_mb(str(root), cfg, settings.loader_batch, max(settings.loader_batches, 4))
        longest = max(c.n_samples for c in index.clips)
        rows.append(
            Row(
                "cache",
                f"{DEFAULT_FORMAT} {size[0]}x{size[1]}",
                settings.loader_batch,
                "worker_rss",
                "limit",
                probe["uss_mb"],
                500.0,
                "MB private",
                probe["uss_mb"] / 500.0,
                None,
                f"peak private resident memory of a forked loader worker, {probe['samples']} samples "
                f"({probe['source']}); its RSS with the shared torch pages {probe['rss_mb']:.0f} MB (a fresh "
                f"`import torch` alone: ~660 MB); frames streamed one at a time (the old layout mapped whole "
                f"clips: {longest} x 691 kB here, 0.95 GB for a 1374-frame clip)",
            )
        )
    return rows

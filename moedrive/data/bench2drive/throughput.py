"""Data-path speed: the real loader against the bare cost of decoding and resizing the same JPEGs.

:func:`measure_loader_throughput` times a ``DataLoader`` over :class:`Bench2DriveDataset` (default collate,
the same as training); :func:`measure_decode_bound` times only :func:`load_camera_jpeg` on the same files with
the same number of worker processes. Their ratio says how much the dataset adds on top of decoding (index
lookups, tensor building, collation, inter-process transfer). Both measure a warm steady state: worker
processes are started and have done one warm-up batch before the clock starts, and nothing is prefetched into
the timed part.
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

from torch.utils.data import DataLoader

from moedrive.data.bench2drive.camera import load_camera_jpeg
from moedrive.data.bench2drive.dataset import Bench2DriveDataset, build_bench2drive_dataset
from moedrive.types import IMAGE


def _dataset(root: str | os.PathLike[str], split: str, cfg: Mapping[str, Any] | None) -> Bench2DriveDataset:
    return build_bench2drive_dataset({"root": str(root), **(cfg or {})}, split)


def measure_loader_throughput(
    root: str | os.PathLike[str],
    split: str = "train",
    workers: int = 0,
    batch_size: int = 32,
    n_batches: int = 20,
    *,
    cfg: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Samples per second delivered by the training loader (``DataLoader`` + default collate).

    Args:
        root: Bench2Drive root (indexed on first use). split: ``train``, ``val`` or ``test``. workers: loader
        worker processes (0: load in this process). batch_size, n_batches: the timed epoch is ``n_batches``
        batches (samples repeat if the split is small). cfg: further dataset options (e.g. ``{"image_size":
        [128, 450], "cache": False}``).
    """
    dataset = _dataset(root, split, cfg)
    indices = [k % len(dataset) for k in range(n_batches * batch_size)]
    loader = DataLoader(
        dataset, batch_size=batch_size, sampler=indices, num_workers=workers, persistent_workers=workers > 0
    )
    warm = iter(loader)
    next(warm)  # starts the workers and touches every code path once
    timed = iter(loader)  # a new epoch: persistent workers first finish (untimed) what the warm-up prefetched
    del warm
    start = time.perf_counter()
    samples = sum(batch[IMAGE].shape[0] for batch in timed)
    seconds = time.perf_counter() - start
    del timed, loader  # shuts the workers down
    return {
        "samples_per_s": samples / seconds,
        "samples": samples,
        "seconds": seconds,
        "workers": workers,
        "batch_size": batch_size,
        "split": split,
        "image_size": list(dataset.image_size),
        "source": "frame cache" if dataset._cache is not None else "jpeg",
    }


def _decode_chunk(paths: Sequence[str], image_size: tuple[int, int], crop: tuple[int, ...] | None) -> int:
    for path in paths:
        load_camera_jpeg(path, image_size, crop)
    return len(paths)


def measure_decode_bound(
    root: str | os.PathLike[str],
    split: str = "train",
    workers: int = 0,
    n_images: int = 640,
    *,
    cfg: Mapping[str, Any] | None = None,
    chunk: int = 8,
) -> dict[str, Any]:
    """Samples per second of decoding + resizing the loader's JPEGs alone, in ``workers`` processes.

    The files are those :func:`measure_loader_throughput` reads first (same split order, same size and crop);
    each process decodes chunks of ``chunk`` files and returns only a count -- no dataset, tensors or
    transfer.
    """
    dataset = _dataset(root, split, {**(cfg or {}), "cache": False})
    paths = [dataset.image_path(k % len(dataset)) for k in range(n_images)]
    chunks = [paths[i : i + chunk] for i in range(0, len(paths), chunk)]
    size, crop = dataset.image_size, dataset.crop
    if workers <= 0:
        _decode_chunk(paths[:chunk], size, crop)  # warm-up
        start = time.perf_counter()
        decoded = sum(_decode_chunk(c, size, crop) for c in chunks)
        seconds = time.perf_counter() - start
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            list(
                pool.map(_decode_chunk, [paths[:1]] * workers, [size] * workers, [crop] * workers)
            )  # start them
            start = time.perf_counter()
            decoded = sum(pool.map(_decode_chunk, chunks, [size] * len(chunks), [crop] * len(chunks)))
            seconds = time.perf_counter() - start
    return {
        "samples_per_s": decoded / seconds,
        "samples": decoded,
        "seconds": seconds,
        "workers": workers,
        "split": split,
        "image_size": list(size),
    }

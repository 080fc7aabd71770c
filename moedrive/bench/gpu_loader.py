"""The GPU-decoding loader of ``moedrive bench --device cuda``: a frame-cache dataset whose samples carry the
cache's JPEG bytes, shipped to the GPU and decoded there in one batched ``torchvision.io.decode_jpeg(...,
device="cuda")`` call. Every piece also runs with ``device="cpu"`` (tests/bench/test_gpu_bench.py)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor

JPEG = "image_jpeg"
"""Sample key of a compact frame (``uint8 [n]`` JPEG bytes); in a batch, the batch's JPEGs back to back."""


JPEG_LENGTHS = "image_jpeg_lengths"
"""Batch key: ``int64 [B]`` byte length of each JPEG in ``JPEG`` (one tensor, so one shared-memory segment per
batch crosses from a loader worker instead of one per sample)."""


# --- the GPU-decoding loader (CPU-testable) ---------------------------------------------------------------------
class CacheBytesDataset(torch.utils.data.Dataset):
    """A :class:`~moedrive.data.bench2drive.dataset.Bench2DriveDataset` with a JPEG frame cache, whose samples
    carry the cache entry's checked bytes (``JPEG``) instead of the decoded ``image``."""

    def __init__(self, dataset: Any) -> None:
        cache = getattr(dataset, "_cache", None)
        if cache is None or cache.format != "jpeg":
            raise ValueError("CacheBytesDataset needs a dataset reading a jpeg frame cache")
        self.dataset = dataset
        self.cache = cache

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, k: int) -> dict[str, Tensor]:
        return self.__getitems__([k])[0]

    def __getitems__(self, indices: Sequence[int]) -> list[dict[str, Tensor]]:
        from moedrive.types import IMAGE

        data = self.dataset
        load = data.load_image
        data.load_image = lambda k, out=None: out  # numeric fields only: the frame ships compressed
        try:
            samples = data.__getitems__(indices)
        finally:
            del data.load_image
            assert data.load_image == load
        for k, sample in zip(indices, samples):
            del sample[IMAGE]
            n = len(data)
            k = int(k) + n if int(k) < 0 else int(k)
            raw = self.cache.read_bytes(int(data._clip[k]), int(data._cache_row[k]))
            sample[JPEG] = torch.frombuffer(bytearray(raw), dtype=torch.uint8)
        return samples


def collate_jpeg(samples: list[dict[str, Tensor]]) -> dict[str, Any]:
    """Default collate for the numeric fields; the JPEGs (of different lengths) concatenated, with their lengths."""
    from torch.utils.data import default_collate

    jpegs = [s.pop(JPEG) for s in samples]
    batch = default_collate(samples)
    batch[JPEG] = torch.cat(jpegs)
    batch[JPEG_LENGTHS] = torch.tensor([t.numel() for t in jpegs], dtype=torch.int64)
    return batch


def split_jpegs(batch: dict[str, Any]) -> list[Tensor]:
    """The batch's JPEG byte tensors (views of ``batch[JPEG]``)."""
    return list(torch.split(batch[JPEG], batch[JPEG_LENGTHS].tolist()))


def decode_jpeg_batch(jpegs: list[Tensor], device: str | torch.device) -> Tensor:
    """``uint8 [B, 3, H, W]`` on ``device`` from a list of JPEG byte tensors: one batched nvJPEG call on CUDA,
    libjpeg-turbo on CPU."""
    from torchvision.io import ImageReadMode, decode_jpeg

    images = decode_jpeg(jpegs, mode=ImageReadMode.RGB, device=device)
    return torch.stack(images)


def gpu_batch(batch: dict[str, Any], device: torch.device) -> dict[str, Tensor]:
    """A ``collate_jpeg`` batch on ``device`` with ``image`` decoded there."""
    from moedrive.types import IMAGE

    out = {k: v.to(device, non_blocking=True) for k, v in batch.items() if k not in (JPEG, JPEG_LENGTHS)}
    out[IMAGE] = decode_jpeg_batch(split_jpegs(batch), device)
    return out

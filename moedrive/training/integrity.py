"""A content hash of a checkpoint's tensors, written with it and verified on every load.

A checkpoint whose zip structure is intact can still hold wrong bytes (a disk or copy error, a file zeroed in
place): ``torch.load`` reads it without complaint and training or inference goes on from wrong weights. Every
checkpoint moedrive writes carries, under :data:`INTEGRITY_KEY`, the SHA-256 of all its tensors (each one's
place in the checkpoint, dtype, shape and bytes, in a fixed order); :func:`content_problem` recomputes it on
load. Checkpoints without the key (written by other tools, or before moedrive stored it) are accepted as they
are. Only torch is imported here, so the inference path (no Lightning) can use it.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator, Mapping
from typing import Any

import torch

#: Where the hash lives in a checkpoint: ``{"sha256": <hex>, "tensors": <count>, "bytes": <total>}``.
INTEGRITY_KEY = "moedrive_integrity"
_CHUNK = 64 << 20  # bytes hashed at once (a large tensor is not copied whole to the CPU)


def _tensors(value: Any, where: str = "") -> Iterator[tuple[str, torch.Tensor]]:
    """Every tensor in a checkpoint's nested dicts and lists, with its path, in a fixed order."""
    if isinstance(value, torch.Tensor):
        yield where, value
    elif isinstance(value, Mapping):
        items = [(str(k), v) for k, v in value.items() if not (where == "" and k == INTEGRITY_KEY)]
        for key, item in sorted(items, key=lambda kv: kv[0]):
            yield from _tensors(item, f"{where}/{key}")
    elif isinstance(value, list | tuple):
        for i, item in enumerate(value):
            yield from _tensors(item, f"{where}[{i}]")


def _update(digest: Any, tensor: torch.Tensor) -> int:
    tensor = tensor.detach()
    if tensor.layout != torch.strided or tensor.is_quantized:  # hashed through a dense copy
        tensor = tensor.to_dense() if tensor.layout != torch.strided else tensor.dequantize()
    flat = tensor.reshape(-1)
    if flat.numel() == 0:
        return 0
    if not flat.is_contiguous():
        flat = flat.contiguous()
    raw = flat.view(torch.uint8)
    for begin in range(0, raw.numel(), _CHUNK):
        digest.update(memoryview(raw[begin : begin + _CHUNK].cpu().numpy()))
    return int(raw.numel())


def content_hash(checkpoint: Mapping[str, Any]) -> dict[str, Any]:
    """The :data:`INTEGRITY_KEY` record of ``checkpoint`` (every tensor but the record itself)."""
    digest = hashlib.sha256()
    count = total = 0
    for where, tensor in _tensors(checkpoint):
        digest.update(f"{where}|{tensor.dtype}|{tuple(tensor.shape)}\n".encode())
        total += _update(digest, tensor)
        count += 1
    return {"sha256": digest.hexdigest(), "tensors": count, "bytes": total}


def add_content_hash(checkpoint: dict[str, Any]) -> dict[str, Any]:
    """Store :func:`content_hash` in ``checkpoint`` (in place) before it is written; returns the record."""
    record = content_hash(checkpoint)
    checkpoint[INTEGRITY_KEY] = record
    return record


def content_problem(checkpoint: Mapping[str, Any]) -> str | None:
    """None when ``checkpoint``'s tensors match its stored hash (or it stores none); else a short reason."""
    stored = checkpoint.get(INTEGRITY_KEY) if isinstance(checkpoint, Mapping) else None
    if stored is None:
        return None
    if not isinstance(stored, Mapping) or not isinstance(stored.get("sha256"), str):
        return f"its {INTEGRITY_KEY} record is malformed"
    found = content_hash(checkpoint)
    if found["sha256"] == stored["sha256"]:
        return None
    if found["tensors"] != stored.get("tensors"):
        return f"it holds {found['tensors']} tensors where {stored.get('tensors')} were written"
    return (
        f"its tensor bytes changed since it was written (sha256 {found['sha256'][:12]}..., "
        f"written {str(stored['sha256'])[:12]}...)"
    )

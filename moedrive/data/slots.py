"""Batches from loader workers in reusable shared memory.

A ``DataLoader`` worker hands each batch to the training process through shared memory. With the default
collate, every tensor of every batch gets a fresh shared-memory segment, and the kernel allocates and zeroes its
pages as the batch is written: for a 256x900 frame that is about 170 page faults, 0.3-0.5 ms a sample on the
machines the benchmark runs on, a quarter of the time it takes to decode the frame from the cache. Here a worker
keeps a few segments and uses them again and again, so their pages are allocated once: the dataset decodes a
batch's images straight into one (:func:`batch_array`), and :class:`SlotCollate` adds the batch's other tensors
behind them and sends the whole batch as that one segment, without a copy.

A segment is used again only after the training process has let go of the batch: each segment carries a flag
(its last page) that the worker sets when it sends the segment, and that the receiving process clears when the
last tensor built on the segment is freed (every view of it included: the flag is cleared by a finalizer of the
memory map the tensors' storages keep alive). Within the worker, a segment is not handed out while an array or a
batch over it lives. A worker whose segments are all held makes a new one, up to ``slots`` per worker, and past
that collates as usual into fresh memory. Nothing waits and no segment is written while anything still reads it.

The tensors the training process receives are ordinary CPU tensors over its own mapping of the segment. Their
storage is not one of torch's shared storages: passing one on to yet another process (a queue,
``share_memory_``) copies it into a new segment, as for any tensor, so the worker's later writes cannot reach it.

Only in loader worker processes on Linux (``os.memfd_create``); elsewhere, and for batches without a large
tensor, this is ``default_collate``.
"""

from __future__ import annotations

import ctypes
import math
import mmap
import os
import weakref
from collections.abc import Mapping, Sequence
from multiprocessing.reduction import DupFd
from typing import Any

import numpy as np
import torch
from torch.utils.data import default_collate, get_worker_info

__all__ = ["SlotCollate", "batch_array", "loader_collate", "slots_supported"]

_PAGE = mmap.PAGESIZE
_ALIGN = 64  # byte alignment of each tensor in a segment


def slots_supported() -> bool:
    """Whether this platform has anonymous shared files (``memfd_create``: Linux)."""
    return hasattr(os, "memfd_create")


class _Slot:
    """One reusable segment: ``capacity`` bytes of data, then one page whose first byte says "held by the
    receiving process". Within the worker, ``holders`` counts the live objects that refer to the data (arrays
    handed to the dataset, batches not yet pickled)."""

    def __init__(self, capacity: int) -> None:
        self.capacity = -(-capacity // _PAGE) * _PAGE
        self.fd = os.memfd_create("moedrive-batch", os.MFD_CLOEXEC)
        os.ftruncate(self.fd, self.capacity + _PAGE)
        self.map = mmap.mmap(self.fd, self.capacity + _PAGE)
        self.address = ctypes.addressof(ctypes.c_char.from_buffer(self.map))
        self.holders = 0

    @property
    def free(self) -> bool:
        return self.holders == 0 and self.map[self.capacity] == 0

    def hold(self, obj: object) -> None:
        """``obj`` refers to the data: the segment is not handed out again while it lives."""
        self.holders += 1
        weakref.finalize(obj, self._unhold)

    def _unhold(self) -> None:
        self.holders -= 1

    def mark_sent(self) -> None:
        self.map[self.capacity] = 1

    def array(self, shape: tuple[int, ...], dtype: np.dtype) -> np.ndarray:
        """A new array over the start of the data (held: every view of it keeps the segment)."""
        owner = np.frombuffer(self.map, dtype=dtype, count=int(np.prod(shape)))
        self.hold(owner)
        return owner.reshape(shape)

    def contains(self, address: int) -> bool:
        return self.address <= address < self.address + self.capacity


class _SlotPool:
    """The segments of one worker process (created in the worker, never inherited: keyed by pid)."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.slots: list[_Slot] = []
        self.pid = os.getpid()

    def acquire(self, nbytes: int) -> _Slot | None:
        """A free segment of at least ``nbytes``, a new one while under the limit, else ``None``."""
        for slot in self.slots:
            if slot.capacity >= nbytes and slot.free:
                return slot
        if len(self.slots) >= self.limit:
            return None
        slot = _Slot(nbytes)
        self.slots.append(slot)
        return slot

    def owner(self, tensor: torch.Tensor) -> _Slot | None:
        address = tensor.data_ptr()
        return next((slot for slot in self.slots if slot.contains(address)), None)


_POOL: _SlotPool | None = None
DEFAULT_SLOTS = 4


def _pool(limit: int = DEFAULT_SLOTS) -> _SlotPool:
    global _POOL
    if _POOL is None or _POOL.pid != os.getpid():
        _POOL = _SlotPool(limit)
    _POOL.limit = max(_POOL.limit, limit)
    return _POOL


def batch_array(shape: Sequence[int], dtype: Any = np.uint8) -> np.ndarray:
    """An array for a dataset to decode a batch into: in a loader worker (Linux), the start of a reusable
    segment, so that :class:`SlotCollate` sends it without a copy (``default_collate`` copies it as usual); in
    the main process, ``np.empty``. The segment is not handed out again while any view of the array lives."""
    shape, dtype = tuple(int(d) for d in shape), np.dtype(dtype)
    if get_worker_info() is not None and slots_supported():
        nbytes = int(np.prod(shape)) * dtype.itemsize
        slot = _pool().acquire(nbytes + nbytes // 16 + (64 << 10))  # room for the batch's other tensors
        if slot is not None:
            return slot.array(shape, dtype)
    return np.empty(shape, dtype=dtype)


def _release(flag: mmap.mmap) -> None:
    flag[0] = 0
    flag.close()


# key -> (byte offset, shape, dtype name) of the tensors a segment carries
Layout = dict[str, tuple[int, tuple[int, ...], str]]


def _rebuild(
    fd: Any, capacity: int, layout: Layout, others: dict[str, Any], order: list[str]
) -> dict[str, Any]:
    """In the receiving process: the batch, its tensors over this process's own mapping of the segment."""
    handle = fd.detach()
    try:
        data = mmap.mmap(handle, capacity)
        flag = mmap.mmap(handle, _PAGE, offset=capacity)
    finally:
        os.close(handle)
    tensors = {
        key: torch.frombuffer(data, dtype=getattr(torch, dtype), count=math.prod(shape), offset=offset).view(
            shape
        )
        for key, (offset, shape, dtype) in layout.items()
    }
    # Every storage keeps ``data`` alive; once no tensor or view uses it, the worker may fill the segment again.
    weakref.finalize(data, _release, flag)
    return {key: tensors[key] if key in tensors else others[key] for key in order}


class _SlotBatch:
    """A collated batch whose tensors lie in one segment (``layout``) and whose other values (``others``) were
    collated as usual; pickled (to the training process) as the segment's descriptor. It marks the segment held by
    the receiver when pickled, while it still holds the segment itself."""

    def __init__(
        self, slot: _Slot, layout: Layout, others: dict[str, Any], order: list[str], *, copied: bool
    ) -> None:
        self.slot, self.layout, self.others, self.order = slot, layout, others, order
        # True: the tensors were stacked into the segment; False: the dataset decoded the images there
        self.copied = copied
        slot.hold(self)

    def __setitem__(self, key: str, value: Any) -> None:  # a collate that wraps this one may add values
        self.others[key] = value
        if key not in self.order:
            self.order.append(key)

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        self.slot.mark_sent()
        return _rebuild, (DupFd(self.slot.fd), self.slot.capacity, self.layout, self.others, self.order)


def _aligned(n: int) -> int:
    return -(-n // _ALIGN) * _ALIGN


def _nbytes(tensor: torch.Tensor, n: int) -> int:
    return tensor.element_size() * tensor.numel() * n


class SlotCollate:
    """``collate_fn`` for loaders with workers: when a batch has a tensor of at least ``min_bytes`` (the images),
    all its tensors go into one reusable shared-memory segment (at most ``slots`` per worker) -- the one the
    dataset decoded the images into (:func:`batch_array`), which is then sent without a copy, else a free one --
    and everything else through ``default_collate``. Samples must be mappings (the dataset's dicts); in the main
    process (no workers), on a platform without ``memfd_create``, or when every segment is held, this is exactly
    ``default_collate``.

    ``slots`` should cover the batches in flight per worker: the loader's ``prefetch_factor`` (2), the one being
    decoded and the one the trainer is working on.
    """

    def __init__(self, slots: int = DEFAULT_SLOTS, min_bytes: int = 1 << 20) -> None:
        if slots < 0:
            raise ValueError(f"slots must be >= 0, got {slots}")
        self.slots = slots
        self.min_bytes = min_bytes

    def __call__(self, samples: Sequence[Any]) -> Any:
        if (
            not self.slots
            or not samples
            or not isinstance(samples[0], Mapping)
            or get_worker_info() is None
            or not slots_supported()
        ):
            return default_collate(samples)
        n, first = len(samples), samples[0]
        tensors = {key: [s[key] for s in samples] for key, value in first.items() if _stackable(value)}
        tensors = {
            key: ts
            for key, ts in tensors.items()
            if all(
                isinstance(t, torch.Tensor) and t.shape == ts[0].shape and t.dtype == ts[0].dtype for t in ts
            )
        }  # the rest (ragged, mixed) goes to default_collate, whose error names the mismatch
        if not any(_nbytes(ts[0], n) >= self.min_bytes for ts in tensors.values()):
            return default_collate(samples)
        pool = _pool(self.slots)
        layout: Layout = {}
        slot, used = None, 0
        for key, ts in tensors.items():  # a batch the dataset decoded into a segment is sent as it lies
            found = _in_place(pool, ts)
            if found is not None:
                slot, offset = found
                layout[key] = (offset, (n, *ts[0].shape), _dtype_name(ts[0].dtype))
                used = offset + _nbytes(ts[0], n)
                break
        copied = slot is None
        if slot is None:
            slot = pool.acquire(sum(_aligned(_nbytes(ts[0], n)) for ts in tensors.values()))
            if slot is None:  # every segment held: collated into fresh memory
                return default_collate(samples)
        for key, ts in tensors.items():
            if key in layout:
                continue
            offset, size = _aligned(used), _nbytes(ts[0], n)
            if offset + size > slot.capacity:
                continue  # no room left: collated as usual
            shape = (n, *ts[0].shape)
            out = torch.frombuffer(slot.map, dtype=ts[0].dtype, count=math.prod(shape), offset=offset)
            torch.stack(ts, out=out.view(shape))
            layout[key] = (offset, shape, _dtype_name(ts[0].dtype))
            used = offset + size
        rest = [{k: v for k, v in s.items() if k not in layout} for s in samples]
        others = default_collate(rest) if rest[0] else {}
        return _SlotBatch(slot, layout, dict(others), list(first), copied=copied)


def _stackable(value: Any) -> bool:
    return isinstance(value, torch.Tensor) and value.layout == torch.strided and value.device.type == "cpu"


def _dtype_name(dtype: torch.dtype) -> str:
    return str(dtype).removeprefix("torch.")


def _in_place(pool: _SlotPool, tensors: list[torch.Tensor]) -> tuple[_Slot, int] | None:
    """(segment, byte offset) of a batch that the dataset decoded into a segment (:func:`batch_array`): the
    samples one after the other, contiguous, in order."""
    head = tensors[0]
    slot = pool.owner(head)
    if slot is None:
        return None
    size, start = _nbytes(head, 1), head.data_ptr()
    if (start - slot.address) % _ALIGN or start + len(tensors) * size > slot.address + slot.capacity:
        return None
    for k, t in enumerate(tensors):
        if not t.is_contiguous() or t.data_ptr() != start + k * size:
            return None
    return slot, start - slot.address


def loader_collate(num_workers: int) -> SlotCollate | None:
    """The ``collate_fn`` moedrive's loaders use: :class:`SlotCollate` with workers, else torch's default."""
    return SlotCollate() if num_workers > 0 and slots_supported() else None

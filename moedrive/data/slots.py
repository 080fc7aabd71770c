"""Batches from loader workers in reusable shared memory.

A ``DataLoader`` worker hands each batch to the training process through shared memory. With the default
collate, every batch gets a fresh shared-memory segment, and the kernel allocates and zeroes its pages as the
batch is written: for a 256x900 frame that is about 170 page faults, 0.3-0.5 ms a sample on the machines the
benchmark runs on, a quarter of the time it takes to decode the frame from the cache. :class:`SlotCollate` writes
the large tensors of a batch (the images) into a few segments per worker that are used again and again, so their
pages are allocated once.

A segment is used again only after the training process has let go of the batch: each segment carries a flag
(its last page) that the worker sets when it fills the segment, and that the receiving process clears when the
tensor built on the segment is freed (every view of it included: the flag is cleared by a finalizer of the
memory map the tensor's storage keeps alive). A worker whose segments are all still held by the training process
makes a new one, up to ``slots`` per worker, and past that collates as usual into a fresh segment. Nothing waits
and no segment is written while anything still reads it.

The tensor the training process receives is an ordinary CPU tensor over its own mapping of the segment. Its
storage is not one of torch's shared storages: passing it on to yet another process (a queue, ``share_memory_``)
copies it into a new segment, as for any tensor, so the worker's later writes cannot reach a copy passed on.

Only in loader worker processes on Linux (``os.memfd_create``); elsewhere, and for small tensors, this is
``default_collate``.
"""

from __future__ import annotations

import ctypes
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
        self.fallbacks = 0  # batches collated into a fresh segment because every segment was held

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
        slot = _pool().acquire(int(np.prod(shape)) * dtype.itemsize)
        if slot is not None:
            return slot.array(shape, dtype)
    return np.empty(shape, dtype=dtype)


def _numpy_dtype(dtype: torch.dtype) -> np.dtype | None:
    try:
        return torch.empty(0, dtype=dtype).numpy().dtype
    except TypeError:  # bfloat16 and friends: no numpy twin
        return None


def _release(flag: mmap.mmap) -> None:
    flag[0] = 0
    flag.close()


def _rebuild(fd: Any, capacity: int, offset: int, shape: tuple[int, ...], dtype: str) -> torch.Tensor:
    """In the receiving process: the batch tensor over this process's own mapping of the segment."""
    handle = fd.detach()
    try:
        data = mmap.mmap(handle, capacity)
        flag = mmap.mmap(handle, _PAGE, offset=capacity)
    finally:
        os.close(handle)
    dt = getattr(torch, dtype)
    numel = int(np.prod(shape))
    itemsize = torch.empty(0, dtype=dt).element_size()
    tensor = torch.frombuffer(data, dtype=dt, count=numel, offset=offset * itemsize).view(shape)
    # The storage keeps ``data`` alive; once no tensor or view uses it, the worker may fill the segment again.
    weakref.finalize(data, _release, flag)
    return tensor


class _SlotTensor:
    """A batch tensor in a segment, pickled (to the training process) as the segment's descriptor; marks the
    segment held by the receiver when pickled (while it still holds the segment itself)."""

    def __init__(
        self, slot: _Slot, offset: int, shape: tuple[int, ...], dtype: torch.dtype, *, copied: bool
    ) -> None:
        self.slot, self.offset, self.shape, self.dtype = slot, offset, shape, dtype
        self.copied = copied  # stacked into the segment (else: decoded there by the dataset)
        slot.hold(self)

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        self.slot.mark_sent()
        dtype = str(self.dtype).removeprefix("torch.")
        return _rebuild, (DupFd(self.slot.fd), self.slot.capacity, self.offset, self.shape, dtype)


class SlotCollate:
    """``collate_fn`` for loaders with workers: tensors of at least ``min_bytes`` a batch are stacked into
    reusable shared-memory segments (at most ``slots`` per worker), everything else goes through
    ``default_collate``. Samples must be mappings (the dataset's dicts); in the main process (no workers), on a
    platform without ``memfd_create``, or when every segment is held, this is exactly ``default_collate``.

    ``slots`` should cover the batches in flight per worker: the loader's ``prefetch_factor`` (2), the one the
    trainer is working on, and one more.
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
        first = samples[0]
        large = [
            key
            for key, value in first.items()
            if isinstance(value, torch.Tensor)
            and value.layout == torch.strided
            and value.device.type == "cpu"
            and value.element_size() * value.numel() * len(samples) >= self.min_bytes
        ]
        if not large:
            return default_collate(samples)
        rest = default_collate([{k: v for k, v in s.items() if k not in large} for s in samples])
        batch = {}
        for key in first:
            batch[key] = self._stack([s[key] for s in samples]) if key in large else rest[key]
        return batch

    def _stack(self, tensors: list[torch.Tensor]) -> Any:
        head = tensors[0]
        shape = (len(tensors), *head.shape)
        if any(t.shape != head.shape or t.dtype != head.dtype for t in tensors):
            return default_collate(tensors)  # its error message names the mismatch
        pool = _pool(self.slots)
        sent = self._in_place(pool, tensors)
        if sent is not None:
            return sent
        dtype = _numpy_dtype(head.dtype)
        slot = None if dtype is None else pool.acquire(head.element_size() * head.numel() * len(tensors))
        if slot is None:
            pool.fallbacks += 1
            return default_collate(tensors)
        out = torch.from_numpy(slot.array(shape, dtype))
        torch.stack(tensors, out=out)
        return _SlotTensor(slot, 0, shape, head.dtype, copied=True)

    @staticmethod
    def _in_place(pool: _SlotPool, tensors: list[torch.Tensor]) -> _SlotTensor | None:
        """The batch as it lies, when the dataset decoded it into a segment (:func:`batch_array`): one after
        the other, contiguous, in order."""
        slot = pool.owner(tensors[0])
        if slot is None:
            return None
        step = tensors[0].numel()
        start = tensors[0].data_ptr()
        for k, t in enumerate(tensors):
            if not t.is_contiguous() or t.data_ptr() != start + k * step * t.element_size():
                return None
        end = start + len(tensors) * step * tensors[0].element_size()
        if end > slot.address + slot.capacity:
            return None
        offset = (start - slot.address) // tensors[0].element_size()
        if (start - slot.address) % tensors[0].element_size():
            return None
        return _SlotTensor(slot, offset, (len(tensors), *tensors[0].shape), tensors[0].dtype, copied=False)


def loader_collate(num_workers: int) -> SlotCollate | None:
    """The ``collate_fn`` moedrive's loaders use: :class:`SlotCollate` with workers, else torch's default."""
    return SlotCollate() if num_workers > 0 and slots_supported() else None

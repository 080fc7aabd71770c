"""Batches in reusable shared memory (moedrive.data.slots): every batch right, none overwritten while held, the
segments reused once released, a tensor passed on copied, the main process untouched."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader, Dataset, default_collate

from moedrive.data.slots import DEFAULT_SLOTS, SlotCollate, batch_array, loader_collate, slots_supported
from moedrive.training.crash_safety import StopsWorkersAtExit

pytestmark = pytest.mark.skipif(not slots_supported(), reason="needs os.memfd_create (Linux)")

SHAPE = (3, 64, 96)  # 18 kB a sample: over min_bytes at batch 8 with min_bytes below


class Frames(Dataset):
    """Sample ``k``: an image filled with ``k % 251`` and its index; ``in_place`` decodes a batch into
    :func:`batch_array` as the Bench2Drive dataset does, else every sample is its own tensor."""

    def __init__(self, n: int = 96, in_place: bool = True) -> None:
        self.n, self.in_place = n, in_place

    def __len__(self) -> int:
        return self.n

    def __getitems__(self, ks: list[int]) -> list[dict[str, torch.Tensor]]:
        if self.in_place:
            images = batch_array((len(ks), *SHAPE), np.uint8)
            for row, k in enumerate(ks):
                images[row] = k % 251
            tensors = torch.from_numpy(images).unbind(0)
        else:
            tensors = [torch.full(SHAPE, k % 251, dtype=torch.uint8) for k in ks]
        return [{"image": t, "index": torch.tensor(k)} for t, k in zip(tensors, ks)]


class Recording(SlotCollate):
    """Adds ``sent_in_place``: whether the batch went out as the dataset decoded it (no copy)."""

    def __call__(self, samples):
        batch = super().__call__(samples)
        batch["sent_in_place"] = torch.tensor(type(batch).__name__ == "_SlotBatch" and batch.copied is False)
        return batch


def _loader(dataset: Dataset, **kw: object) -> DataLoader:
    """The training loaders' class (moedrive's: an iterator freed with an exception's traceback ends its
    workers at once, where torch's would wait 5 s for a stop message that never arrives)."""
    kw.setdefault("collate_fn", Recording(min_bytes=1 << 14))
    return StopsWorkersAtExit(dataset, batch_size=8, num_workers=1, persistent_workers=True, **kw)


def _right(batch: dict[str, torch.Tensor]) -> bool:
    fill = (batch["index"] % 251).to(torch.uint8).view(-1, 1, 1, 1)
    return bool((batch["image"] == fill).all())


def _segment(tensor: torch.Tensor) -> str:
    """The file behind ``tensor``'s memory in this process (``/proc/self/maps``): name and inode."""
    address = tensor.data_ptr()
    with open("/proc/self/maps") as f:
        for line in f:
            fields = line.split()
            lo, hi = (int(x, 16) for x in fields[0].split("-"))
            if lo <= address < hi:
                return " ".join(fields[4:])
    raise AssertionError("address not mapped")


@pytest.mark.parametrize("in_place", [True, False], ids=["decoded-into-segment", "stacked-into-segment"])
def test_batches_are_right_and_segments_are_reused_once_released(in_place: bool) -> None:
    loader = _loader(Frames(in_place=in_place))
    segments = set()
    for _ in range(2):
        for batch in loader:
            assert _right(batch)
            assert batch["image"].shape == (8, *SHAPE) and batch["index"].dtype == torch.int64
            assert bool(batch["sent_in_place"]) is in_place
            segments.add(_segment(batch["image"]))
            assert _segment(batch["index"]) == _segment(batch["image"])  # one segment carries the whole batch
            del batch
    assert all("moedrive-batch" in s for s in segments), segments
    # 24 batches, each dropped before the next but two (prefetch) arrive: a handful of segments serve them all
    assert len(segments) <= DEFAULT_SLOTS, segments


def test_a_held_batch_is_never_overwritten() -> None:
    """Keep every batch (and views of some) of three epochs: more than the worker has segments. Each must still
    hold its own values at the end: a held segment is not refilled, the worker falls back to fresh memory."""
    loader = _loader(Frames(n=80))
    kept, views = [], []
    for _ in range(3):
        for batch in loader:
            kept.append(batch)
            views.append((batch["image"][3, 1], int(batch["index"][3])))
    assert len(kept) == 30
    assert all(_right(b) for b in kept)
    assert all(bool((v == k % 251).all()) for v, k in views)
    assert len({_segment(b["image"]) for b in kept}) == 30  # none shared two held batches


def test_views_alone_keep_the_segment() -> None:
    loader = _loader(Frames(n=160))
    views = []
    for batch in loader:
        views.append((batch["image"][0], int(batch["index"][0])))  # a view; the batch itself is dropped
        del batch
    assert all(bool((v == k % 251).all()) for v, k in views)


def test_a_tensor_passed_on_is_copied_not_shared() -> None:
    """The received tensor is not one of torch's shared storages: sharing it (as a queue to another process
    does) moves it into a new segment, so the worker refilling its own segment later cannot reach it."""
    batch = next(iter(_loader(Frames())))
    image = batch["image"]
    assert not image.is_shared()
    before = _segment(image)
    values = image.clone()
    image.share_memory_()
    assert image.is_shared() and _segment(image) != before
    assert torch.equal(image, values)


def test_in_the_main_process_it_is_default_collate() -> None:
    samples = Frames(in_place=True).__getitems__(list(range(8)))
    assert not isinstance(samples[0]["image"].numpy().base, np.memmap)
    ours, theirs = SlotCollate(min_bytes=1)(samples), default_collate(samples)
    assert ours.keys() == theirs.keys()
    assert all(torch.equal(ours[k], theirs[k]) for k in ours)
    assert loader_collate(0) is None and isinstance(loader_collate(2), SlotCollate)


def test_mismatched_shapes_get_default_collates_error() -> None:
    class Ragged(Frames):
        def __getitems__(self, ks):
            return [{"image": torch.zeros(3, 8 + k, 8, dtype=torch.uint8)} for k in ks]

    with pytest.raises(RuntimeError, match="stack expects each tensor to be equal size"):
        next(iter(_loader(Ragged(in_place=False), collate_fn=SlotCollate(min_bytes=1))))


def test_bad_slot_count() -> None:
    with pytest.raises(ValueError, match="slots must be >= 0, got -1"):
        SlotCollate(slots=-1)

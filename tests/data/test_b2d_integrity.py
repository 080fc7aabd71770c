"""Files changed after indexing are named when read; index files are replaced whole or not at all."""

from __future__ import annotations

import os

import numpy as np
import pytest

import moedrive.data.bench2drive.index as index_module
from moedrive.cli.data import main
from moedrive.data.bench2drive import build_bench2drive_dataset, build_index, load_index
from moedrive.data.bench2drive.errors import ConfigError, StaleFileError
from moedrive.data.bench2drive.generator import break_clip

CLIP = "Accident_Town01_Route1_Weather1"


def _dataset(root, **cfg):
    return build_bench2drive_dataset(
        {"root": str(root), "image_size": [16, 32], "index_workers": 0, "cache": False, **cfg}, "train"
    )


def test_index_records_size_and_mtime_of_every_camera_file(make_clip):
    clip = make_clip(CLIP)
    index, _ = build_index(make_clip.root, progress=False)
    stats = index.arrays["image_stats"]
    assert stats.shape == (4, 1, 2) and stats.dtype == np.int64
    for frame in range(4):
        st = os.stat(clip / f"camera/rgb_front/{frame:05d}.jpg")
        assert tuple(stats[frame, 0]) == (st.st_size, st.st_mtime_ns)


def test_a_jpeg_damaged_after_indexing_is_named_when_read(make_clip):
    clip = make_clip(CLIP)
    dataset = _dataset(make_clip.root)
    assert dataset[2]["image"].dtype.is_floating_point is False
    jpeg = clip / "camera/rgb_front/00002.jpg"
    size, mtime = jpeg.stat().st_size, jpeg.stat().st_mtime_ns
    break_clip(clip, "zeroed_jpeg", frame=2)  # zeros in the middle, markers intact, written in place
    if jpeg.stat().st_mtime_ns == mtime:  # a coarse clock: make the in-place write visible
        os.utime(jpeg, ns=(mtime + 1_000_000, mtime + 1_000_000))
    assert jpeg.stat().st_size == size
    data = jpeg.read_bytes()
    assert data[:2] == b"\xff\xd8" and data[-2:] == b"\xff\xd9"
    assert dataset[1]["image"] is not None  # other frames still read
    for reopened in (dataset, _dataset(make_clip.root)):  # also a new dataset: the folder looks unchanged
        with pytest.raises(StaleFileError, match=r"00002\.jpg: changed after the index was built") as err:
            reopened[2]
        assert "re-run `moedrive data index" in str(err.value)
    (clip / "camera/rgb_front/00003.jpg").unlink()
    with pytest.raises(StaleFileError, match=r"00003\.jpg: deleted after the index was built"):
        dataset[3]
    # re-indexing looks at the new bytes: this damage happens to break the decode, so the clip is skipped
    assert main(["index", str(make_clip.root), "--workers", "0", "--no-progress"]) == 0
    skipped = load_index(make_clip.root).meta["skipped"]
    assert [(s["clip"], s["reason"], s["file"]) for s in skipped] == [
        (CLIP, "corrupt_image", "camera/rgb_front/00002.jpg")
    ]


def test_a_failed_index_write_keeps_the_previous_index(make_clip, monkeypatch):
    make_clip(CLIP)
    first, _ = build_index(make_clip.root, progress=False)
    make_clip("Accident_Town01_Route2_Weather1")

    def full_disk(path, array):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(index_module, "_write_npy", full_disk)
    with pytest.raises(ConfigError, match="No space left on device.*previous index is unchanged"):
        build_index(make_clip.root, progress=False)
    kept = load_index(make_clip.root)
    assert kept.build_id == first.build_id and len(kept.clips) == 1
    leftovers = [p.name for p in make_clip.root.iterdir() if ".tmp" in p.name or ".old" in p.name]
    assert leftovers == []

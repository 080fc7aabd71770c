"""The frame cache: where it lives, what it stores, bounded memory, and corrupt entries named instead of used."""

from __future__ import annotations

import json
import os
import tracemalloc
import zlib
from pathlib import Path

import numpy as np
import pytest

from moedrive.cli.data import main
from moedrive.data.bench2drive.cache import (
    CacheEntryError,
    FrameCache,
    cache_directory,
    decode_frame,
    encode_frame,
    user_cache_base,
)
from moedrive.data.bench2drive.camera import chw_array, open_camera_jpeg
from moedrive.data.bench2drive.dataset import Bench2DriveConfig, build_bench2drive_dataset
from moedrive.data.bench2drive.generator import write_clip
from moedrive.data.bench2drive.index import build_index, load_index
from moedrive.data.bench2drive.scan import check_images

SOURCE = (72, 128)  # generated JPEG size
SIZE = (36, 64)  # cached size


def _cfg(root: Path, **extra: object) -> dict:
    # options spelt out (the CLI's and the dataset's defaults are not the point here): no index rebuild
    return {"root": str(root), "image_size": list(SIZE), "index_workers": 0, "nan_heading": "zero", **extra}


def _build(root: Path, fmt: str = "jpeg", cache_dir: Path | None = None, **extra: object):
    options = Bench2DriveConfig.from_dict(_cfg(root, **extra)).scan_options  # the dataset's, so no rebuild
    index, _ = build_index(
        root, options=options, cache_size=SIZE, cache_format=fmt, cache_dir=cache_dir, progress=False
    )
    return index


@pytest.fixture
def tree(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    root = tmp_path / "root"
    write_clip(root, "Accident_Town01_Route1_Weather1", n_frames=34, image_size=SOURCE, jpeg_quality=90)
    write_clip(root, "HardBreakRoute_Town01_Route2_Weather1", n_frames=30, image_size=SOURCE, seed=3)
    return root


def test_default_location_is_the_user_cache_keyed_by_root(tree: Path, tmp_path: Path, monkeypatch) -> None:
    assert user_cache_base() == tmp_path / "xdg" / "moedrive"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert user_cache_base() == tmp_path / "home" / ".cache" / "moedrive"
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))

    index = _build(tree)
    directory = cache_directory(index.index_dir, "rgb_front", SIZE, None, root=tree)
    assert directory.parent.parent == tmp_path / "xdg" / "moedrive" / "frames"
    assert directory.name == f"rgb_front_{SIZE[0]}x{SIZE[1]}"
    assert (directory / "meta.json").is_file()
    assert not any(p.name.startswith("bench2drive_cache") for p in tree.iterdir())  # nothing in the data root
    # another root (or another index folder of the same root) gets another key
    other = cache_directory(tmp_path / "elsewhere", "rgb_front", SIZE, None, root=tree)
    assert other.parent != directory.parent and other.name == directory.name

    meta = json.loads((directory / "meta.json").read_text())
    frames = sorted(directory.glob("*.frames"))
    assert meta["format"] == "jpeg" and meta["n_samples"] == index.n_samples == 8 + 4
    assert meta["bytes"] == sum(p.stat().st_size for p in frames)
    jpegs = [
        os.path.getsize(tree / c.name / "camera" / "rgb_front" / f"{f:05d}.jpg")
        for c in index.clips
        for f in range(c.n_samples)
    ]
    assert meta["source_jpeg_bytes"] == sum(jpegs)

    data = build_bench2drive_dataset(_cfg(tree), "train")
    assert data._cache is not None and data._cache.directory == directory


def test_cache_dir_option_cli_and_dataset(tree: Path, tmp_path: Path, capsys) -> None:
    base = tmp_path / "mine"
    argv = ["index", str(tree), "--cache", "--cache-dir", str(base), "--image-size", *map(str, SIZE)]
    assert main([*argv, "--nan-heading", "zero", "--workers", "0", "--no-progress", "--measure", "4"]) == 0
    out = capsys.readouterr().out
    assert f"frame cache: {base}" in out and "kB a sample" in out and "built in" in out
    assert "samples/s from the cache" in out
    assert not (tmp_path / "xdg").exists()  # the default location was not used
    assert build_bench2drive_dataset(_cfg(tree), "train")._cache is None  # not where the default points
    data = build_bench2drive_dataset(_cfg(tree, cache_dir=str(base)), "train")
    assert data._cache is not None
    assert main(["index", str(tree), "--cache", "--cache-format", "gif", "--workers", "0"]) == 2


@pytest.mark.parametrize("fmt", ["jpeg", "raw", "png", "webp"])
def test_cached_pixels_match_decoding(tree: Path, fmt: str) -> None:
    _build(tree, fmt)
    cached = build_bench2drive_dataset(_cfg(tree), "train")
    decoded = build_bench2drive_dataset(_cfg(tree, cache=False), "train")
    assert cached._cache is not None and cached._cache.format == fmt
    for k in range(len(cached)):
        a, b = cached[k]["image"].numpy().astype(int), decoded[k]["image"].numpy().astype(int)
        assert a.shape == b.shape == (3, *SIZE)
        if fmt == "jpeg":  # lossy: close
            assert np.abs(a - b).mean() < 4.0, k  # at 36x64 with sharp bars; 256x900: docs
        else:
            np.testing.assert_array_equal(a, b)


def test_encode_decode_roundtrip_and_size_check() -> None:
    image = np.random.default_rng(0).integers(0, 256, (20, 30, 3), dtype=np.uint8)
    for fmt in ("raw", "png", "webp"):
        np.testing.assert_array_equal(decode_frame(encode_frame(image, fmt), fmt, (20, 30)), chw_array(image))
    with pytest.raises(ValueError, match="decodes to 30x20, not 20x30"):  # W x H
        decode_frame(encode_frame(image, "png"), "png", (30, 20))
    with pytest.raises(ValueError, match="unknown frame cache format"):
        encode_frame(image, "gif")


def _peak(fn) -> int:
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_memory_is_one_frame_not_one_clip(tmp_path: Path) -> None:
    """Writing (the scan) and reading hold a frame or two, whatever the clip's length (numpy buffers and Python
    bytes are traced)."""
    from moedrive.data.bench2drive.cache import prepare_cache

    root = tmp_path / "root"
    size = (96, 160)
    frame_bytes = 3 * size[0] * size[1]
    peaks = {}
    for name, n in (("Accident_Town01_Route1_Weather1", 10), ("Accident_Town01_Route2_Weather1", 200)):
        clip = write_clip(root, name, n_frames=n + 26, image_size=size)
        spec = prepare_cache(root, clip, "rgb_front", size, None, cache_dir=tmp_path / "c", fmt="raw")
        peaks[n] = _peak(lambda c=clip, n=n, s=spec: check_images(c.name, c, "rgb_front", np.arange(n), s))
    assert peaks[200] < 8 * frame_bytes, peaks[200] / frame_bytes  # the whole clip: 200 frames
    assert peaks[200] < peaks[10] + 3 * frame_bytes, (peaks[10] / frame_bytes, peaks[200] / frame_bytes)

    index, _ = build_index(
        root, cache_size=size, cache_format="raw", cache_dir=tmp_path / "c", progress=False
    )
    cache = FrameCache.open(index, size, None, cache_dir=tmp_path / "c")
    assert cache is not None
    out = np.empty((3, *size), dtype=np.uint8)
    long = next(k for k, c in enumerate(index.clips) if c.n_samples == 200)
    cache.read_into(long, 0, out)  # opens the descriptor and maps the entry table
    read_peak = _peak(lambda: [cache.read_into(long, row, out) for row in range(200)])
    assert read_peak < 3 * frame_bytes, read_peak / frame_bytes
    cache.close()


def _garble(path: Path, offset: int) -> None:
    with open(path, "r+b") as f:
        f.seek(offset)
        byte = f.read(1)
        f.seek(offset)
        f.write(bytes([byte[0] ^ 0xFF]))


def test_corrupt_entry_is_named(tree: Path) -> None:
    _build(tree)
    data = build_bench2drive_dataset(_cfg(tree), "train")
    cache = data._cache
    assert cache is not None
    entries = np.asarray(cache.entries)
    k = 2  # a sample of the first clip
    clip, row = int(data._clip[k]), int(data._cache_row[k])
    entry = entries[int(cache.clip_starts[clip]) + row]
    frames = cache.directory / f"{cache.clip_names[clip]}.frames"
    _garble(frames, int(entry[1]) + int(entry[2]) // 2)
    with pytest.raises(CacheEntryError) as info:
        data[k]
    message = str(info.value)
    assert f"entry {row} of clip {cache.clip_names[clip]}" in message
    assert "garbled: crc32" in message and str(frames) in message
    assert f"{int(entry[4]):05d}.jpg" in message and "--cache" in message

    # a truncated file: the last entry of the clip is cut short
    last_row = cache.meta["clips"][cache.clip_names[clip]]["n_samples"] - 1
    last = entries[int(cache.clip_starts[clip]) + last_row]
    os.truncate(frames, int(last[1]) + 5)
    cache.close()
    reader = FrameCache.open(load_index(tree), SIZE, None)
    assert reader is not None
    with pytest.raises(CacheEntryError, match=f"entry {last_row} of clip .*truncated: 5 of"):
        reader.frame(clip, last_row)


def test_entry_that_decodes_wrong_is_named(tree: Path) -> None:
    index = _build(tree, "png")
    cache = FrameCache.open(index, SIZE, None)
    assert cache is not None
    # a valid PNG of another size in place of entry 0, with a matching CRC: the size check catches it
    entries = np.load(cache.directory / "entries.npy")
    other = encode_frame(np.zeros((SIZE[0] + 1, SIZE[1], 3), np.uint8), "png")
    frames = cache.directory / f"{cache.clip_names[0]}.frames"
    blob = frames.read_bytes()
    frames.write_bytes(other + blob)
    entries[0, 1:4] = (0, len(other), zlib.crc32(other))
    np.save(cache.directory / "entries.npy", entries)
    with pytest.raises(
        CacheEntryError, match=r"entries\.npy fails its content check"
    ):  # opening sees the edit
        FrameCache.open(index, SIZE, None)
    cache = FrameCache(cache.directory, cache.clip_names, list(cache.clip_starts), cache.meta)  # past it
    with pytest.raises(CacheEntryError, match=f"entry 0 of clip .*decodes to {SIZE[1]}x{SIZE[0] + 1}"):
        cache.frame(0, 0)


def test_scan_without_cache_decodes_and_same_frame_as_reader(tree: Path) -> None:
    index = _build(tree, "raw")
    cache = FrameCache.open(index, SIZE, None)
    assert cache is not None
    path = tree / index.clips[1].name / "camera" / "rgb_front" / "00002.jpg"
    np.testing.assert_array_equal(cache.frame(1, 2), chw_array(open_camera_jpeg(path, SIZE)))


@pytest.mark.parametrize("cached", [True, False], ids=["frame-cache", "jpeg"])
def test_worker_batches_equal_the_samples(tree: Path, cached: bool) -> None:
    """The training loader with a worker (batches decoded into reusable shared segments, moedrive.data.slots)
    delivers exactly what the dataset gives sample by sample in this process, over two epochs."""
    import torch
    from torch.utils.data import DataLoader

    from moedrive.data.slots import SlotCollate

    if cached:
        _build(tree)
    data = build_bench2drive_dataset(_cfg(tree, cache=cached), "train")
    assert (data._cache is not None) is cached
    collate = SlotCollate(min_bytes=1)  # tiny frames: every tensor field through the segments
    loader = DataLoader(data, batch_size=4, num_workers=1, persistent_workers=True, collate_fn=collate)
    order = list(range(len(data)))
    for _ in range(2):
        seen = 0
        for batch in loader:
            for row in range(batch["image"].shape[0]):
                sample = data[order[seen + row]]
                assert all(torch.equal(batch[key][row], sample[key]) for key in sample), seen + row
            seen += batch["image"].shape[0]
        assert seen == len(data)

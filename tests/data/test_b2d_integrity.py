"""Files changed after indexing are named when read; index files are replaced whole or not at all."""

from __future__ import annotations

import json
import logging
import os
import re

import numpy as np
import pytest

import moedrive.data.bench2drive.index as index_module
from moedrive.cli.data import main
from moedrive.data.bench2drive import build_bench2drive_dataset, build_index, load_index
from moedrive.data.bench2drive.cache import CacheIntegrityError
from moedrive.data.bench2drive.dataset import Bench2DriveConfig
from moedrive.data.bench2drive.errors import ConfigError, IndexIntegrityError, StaleFileError
from moedrive.data.bench2drive.generator import break_clip

CLIP = "Accident_Town01_Route1_Weather1"


def _dataset(root, **cfg):
    return build_bench2drive_dataset(
        {"root": str(root), "image_size": [16, 32], "index_workers": 0, "cache": False, **cfg}, "train"
    )


def _dataset_options(**cfg):
    """The scan options the dataset of :func:`_dataset` uses (an index built with them is not rebuilt)."""
    return Bench2DriveConfig.from_dict({"root": ".", "image_size": [16, 32], **cfg}).scan_options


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


# --- content hashes (issue 18): bytes changed with the file structure intact are caught on load -------------
def _flip_last_byte(path) -> None:
    """One data byte changed, the .npy header (shape, dtype) intact: np.load still reads the file."""
    data = bytearray(path.read_bytes())
    data[-1] ^= 0x5A
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("name", ["speed.npy", "waypoints.npy", "teacher_feature.npy", "meta.json"])
def test_an_index_file_with_changed_bytes_is_named_and_rebuilt(make_clip, caplog, name):
    make_clip(CLIP)
    make_clip("Accident_Town01_Route2_Weather1", seed=5)
    first, _ = build_index(make_clip.root, options=_dataset_options(), progress=False)
    speed, teacher = first.arrays["speed"].copy(), np.array(first.arrays["teacher_feature"])
    path = make_clip.root / "bench2drive_index" / name
    if name == "meta.json":  # still valid JSON of the same shape: one clip's annotation count edited
        text = path.read_text()
        assert text.count('"n_annotations": 30') == 2
        path.write_text(text.replace('"n_annotations": 30', '"n_annotations": 31', 1))
    else:
        _flip_last_byte(path)
        assert np.load(path, allow_pickle=False).shape[0] == 8  # the structure is intact
    with pytest.raises(
        IndexIntegrityError, match=rf"{re.escape(str(path))} fails its content check \(sha256 "
    ):
        load_index(make_clip.root)
    # the dataset rebuilds it, saying why in one line
    with caplog.at_level(logging.WARNING, logger="moedrive.data.bench2drive.index"):
        dataset = _dataset(make_clip.root)
    warnings = [r.getMessage() for r in caplog.records if "content check" in r.getMessage()]
    assert len(warnings) == 1 and name in warnings[0] and warnings[0].endswith("rebuilding the index")
    assert "\n" not in warnings[0] and len(dataset) == 8
    rebuilt = load_index(make_clip.root)
    np.testing.assert_array_equal(rebuilt.arrays["speed"], speed)
    np.testing.assert_array_equal(rebuilt.arrays["teacher_feature"], teacher)


def test_an_index_without_hashes_is_refused_by_a_verified_load(make_clip):
    make_clip(CLIP)
    build_index(make_clip.root, progress=False)
    meta_path = make_clip.root / "bench2drive_index" / "meta.json"
    meta = json.loads(meta_path.read_text())
    del meta["hashes"]
    meta["meta_sha256"] = index_module.meta_digest(meta)
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(IndexIntegrityError, match="records no content hashes"):
        load_index(make_clip.root)
    assert load_index(make_clip.root, verify=False).n_samples == 4


@pytest.mark.parametrize("name", ["entries.npy", "meta.json"])
def test_a_frame_cache_file_with_changed_bytes_is_refused_in_one_line(make_clip, tmp_path, name):
    make_clip(CLIP)
    cfg = {"cache": True, "cache_dir": str(tmp_path / "cache"), "image_size": [16, 32]}
    build_index(
        make_clip.root,
        options=_dataset_options(),
        cache_size=(16, 32),
        cache_dir=cfg["cache_dir"],
        progress=False,
    )
    assert _dataset(make_clip.root, **cfg)[0]["image"].shape == (3, 16, 32)  # the cache is used
    (directory,) = (tmp_path / "cache" / "frames").glob("*/rgb_front_16x32")
    path = directory / name
    if name == "meta.json":
        text = path.read_text()
        assert '"quality": 90' in text
        path.write_text(text.replace('"quality": 90', '"quality": 91'))
    else:
        _flip_last_byte(path)
    with pytest.raises(CacheIntegrityError) as err:
        _dataset(make_clip.root, **cfg)
    message = str(err.value)
    assert message.startswith(f"frame cache file {path} fails its content check (sha256 ")
    assert "rebuild the cache with `moedrive data index ROOT --cache`" in message and "\n" not in message
    assert (
        main(
            [
                "index",
                str(make_clip.root),
                "--workers",
                "0",
                "--no-progress",
                "--cache",
                "--cache-dir",
                cfg["cache_dir"],
                "--image-size",
                "16",
                "32",
                "--measure",
                "0",
            ]
        )
        == 0
    )
    assert _dataset(make_clip.root, **cfg)[0]["image"].shape == (3, 16, 32)  # rebuilt: accepted again

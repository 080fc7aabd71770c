"""The stored index: safe formats, reuse without rescanning, rebuild when stale, the frame cache, the CLI."""

from __future__ import annotations

import json
import pickle
import subprocess
import sys

import numpy as np
import pytest
import torch

import moedrive.data.bench2drive.index as index_module
from moedrive.cli.data import main
from moedrive.data.bench2drive import (
    ScanOptions,
    build_bench2drive_dataset,
    build_index,
    ensure_index,
    load_index,
)
from moedrive.data.bench2drive.camera import load_camera_jpeg
from moedrive.data.bench2drive.errors import IndexFormatError
from moedrive.data.bench2drive.generator import write_clip

SMALL_SIZE = [16, 32]


def _cfg(root, **cfg) -> dict:
    return {"root": str(root), "image_size": SMALL_SIZE, "index_workers": 0, **cfg}


def test_index_files_are_plain_npy_and_json(make_clip):
    make_clip("Accident_Town01_Route1_Weather1")
    make_clip("EnterActorFlow_Town01_Route2_Weather1", n_frames=40)
    index, summary = build_index(make_clip.root, progress=False)
    files = sorted(index.directory.iterdir())
    assert {f.suffix for f in files} == {".npy", ".json"}
    for f in files:
        if f.suffix == ".npy":
            array = np.load(f, allow_pickle=False)  # raises if anything were pickled
            assert array.shape[0] == 4 + 14 and array.dtype != object
        else:
            json.loads(f.read_text())
    assert json.loads((make_clip.root / "index_summary.json").read_text()) == summary
    reloaded = load_index(make_clip.root)
    assert [c.name for c in reloaded.clips] == [
        "Accident_Town01_Route1_Weather1",
        "EnterActorFlow_Town01_Route2_Weather1",
    ]
    assert [(c.start, c.n_samples) for c in reloaded.clips] == [(0, 4), (4, 14)]
    np.testing.assert_array_equal(reloaded.arrays["waypoints"], index.arrays["waypoints"])


def test_loading_a_current_index_reads_no_annotation(make_clip, monkeypatch):
    make_clip("Accident_Town01_Route1_Weather1")
    first = build_bench2drive_dataset(_cfg(make_clip.root), "train")[2]

    def no_scan(*args, **kwargs):
        raise AssertionError("the index was rescanned")

    monkeypatch.setattr(index_module, "_scan_all", no_scan)
    monkeypatch.setattr(index_module, "scan_clip_or_error", no_scan)
    again = build_bench2drive_dataset(_cfg(make_clip.root), "train")[2]
    assert all(torch.equal(again[k], v) for k, v in first.items())


def test_stale_or_other_options_index_is_rebuilt(make_clip, caplog):
    make_clip("Accident_Town01_Route1_Weather1")
    root = make_clip.root
    options = ScanOptions()
    assert len(ensure_index(root, options=options, workers=0).clips) == 1
    make_clip("Accident_Town01_Route2_Weather1")  # a new clip folder
    with caplog.at_level("INFO"):
        index = ensure_index(root, options=options, workers=0)
    assert len(index.clips) == 2 and "clip folders changed" in caplog.text
    make_clip("Accident_Town01_Route3_Weather1", teacher=False)  # only valid without teacher targets
    caplog.clear()
    with caplog.at_level("INFO"):
        index = ensure_index(root, options=ScanOptions(teacher=False), workers=0)
    assert len(index.clips) == 3 and "teacher: True -> False" in caplog.text
    assert index.meta["skipped"] == []
    assert "teacher_feature" not in index.arrays
    (root / "bench2drive_index" / "speed.npy").write_bytes(b"garbage")  # a damaged index is rebuilt too
    assert len(ensure_index(root, options=ScanOptions(teacher=False), workers=0).clips) == 3


def test_a_rebuild_by_another_dataset_does_not_corrupt_one_in_use(make_clip):
    make_clip("Accident_Town01_Route1_Weather1", seed=3)
    make_clip(
        "Accident_Town01_Route2_Weather1", seed=4, teacher=False
    )  # only indexed without teacher targets
    with_teacher = build_bench2drive_dataset(_cfg(make_clip.root), "train")
    expected = with_teacher[2]["teacher_feature"].clone()
    spawned = pickle.loads(pickle.dumps(with_teacher))  # what a spawn-started loader worker receives
    without = build_bench2drive_dataset(_cfg(make_clip.root, teacher=False), "train")  # rebuilds the index
    assert len(with_teacher) == 4 and len(without) == 8
    assert torch.equal(with_teacher[2]["teacher_feature"], expected)
    with pytest.raises(IndexFormatError, match="rebuilt"):
        spawned[2]


def test_index_out_of_tree_and_parallel_scan_match(make_clip, tmp_path):
    for k in range(3):
        make_clip(f"Accident_Town01_Route{k}_Weather1", seed=k)
    serial, _ = build_index(make_clip.root, tmp_path / "a", workers=0, progress=False)
    parallel, _ = build_index(make_clip.root, tmp_path / "b", workers=2, progress=False)
    assert not (make_clip.root / "bench2drive_index").exists()
    for name, array in serial.arrays.items():
        np.testing.assert_array_equal(array, parallel.arrays[name], err_msg=name)
    assert serial.build_id == parallel.build_id


def test_frame_cache_gives_the_same_pixels_as_decoding(make_clip, capsys, tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))  # the cache's default base folder
    make_clip("Accident_Town01_Route1_Weather1")
    root = make_clip.root
    argv = ["index", str(root), "--cache", "--cache-format", "raw", "--image-size", "16", "32"]
    assert main([*argv, "--workers", "0", "--no-progress"]) == 0  # raw: lossless, so pixels are equal
    assert "frame cache:" in capsys.readouterr().out
    cached = build_bench2drive_dataset(_cfg(root), "train")
    decoded = build_bench2drive_dataset(_cfg(root, cache=False), "train")
    assert cached._cache is not None and decoded._cache is None
    for k in range(len(cached)):
        assert torch.equal(cached[k]["image"], decoded[k]["image"])
        hwc = load_camera_jpeg(decoded.image_path(k), (16, 32))
        assert torch.equal(decoded[k]["image"], torch.from_numpy(hwc).permute(2, 0, 1))
    # another size has no cache; a rebuilt index with other samples invalidates the old one
    assert build_bench2drive_dataset(_cfg(root, image_size=[8, 16]), "train")._cache is None
    write_clip(root, "Accident_Town01_Route2_Weather1", n_frames=30, image_size=(18, 32))
    assert build_bench2drive_dataset(_cfg(root), "train")._cache is None


def test_cli_as_module_prints_table_and_rejects_bad_usage(make_clip, tmp_path):
    make_clip("Accident_Town01_Route1_Weather1")
    out_dir = tmp_path / "out"
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "moedrive.cli.data",
            "index",
            str(make_clip.root),
            "--out",
            str(out_dir),
            "--workers",
            "0",
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    assert run.returncode == 0, run.stderr
    assert "Overtaking" in run.stdout and "clips / samples" in run.stdout
    assert (out_dir / "index_summary.json").is_file() and (
        out_dir / "bench2drive_index" / "meta.json"
    ).is_file()
    assert main(["index", str(tmp_path / "missing")]) == 2
    assert main(["index"]) == 2
    assert main(["frobnicate"]) == 2


@pytest.mark.slow
def test_official_split_counts(official_tree, capsys):
    assert main(["index", str(official_tree), "--workers", "2", "--no-progress"]) == 0
    out = capsys.readouterr().out
    summary = json.loads((official_tree / "index_summary.json").read_text())
    expected = {
        "train": {
            "merging": 306,
            "overtaking": 230,
            "emergency_brake": 271,
            "give_way": 30,
            "traffic_sign": 376,
        },
        "val": {"merging": 16, "overtaking": 11, "emergency_brake": 15, "give_way": 2, "traffic_sign": 20},
    }
    assert summary["clips"] == expected
    assert summary["samples"] == expected  # one sample per clip in this tree
    assert summary["totals"]["train"] == {"clips": 950, "entries": 1213, "samples": 950}
    assert summary["totals"]["val"] == {"clips": 50, "entries": 64, "samples": 50}
    assert summary["skipped"] == [] and summary["val_clips"] == {
        "source": "official",
        "listed": 50,
        "indexed": 50,
    }
    rows = {line[:24].strip(): line[24:].split() for line in out.splitlines()}
    assert rows["Merging"] == ["306", "16", "306", "16"]
    assert rows["Overtaking"] == ["230", "11", "230", "11"]
    assert rows["Emergency Brake"] == ["271", "15", "271", "15"]
    assert rows["Give Way"] == ["30", "2", "30", "2"]
    assert rows["Traffic Sign"] == ["376", "20", "376", "20"]
    assert rows["entries (multi-label)"] == ["1213", "64"]
    assert rows["clips / samples"] == ["950", "50", "950", "50"]

"""``moedrive bench --device cuda``: one clear line without a GPU; its loader pieces (JPEG bytes shipped, decoded
on the device) checked on CPU with ``device="cpu"``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from moedrive.bench.gpu_loader import (
    JPEG,
    CacheBytesDataset,
    collate_jpeg,
    decode_jpeg_batch,
    gpu_batch,
    split_jpegs,
)
from moedrive.data.bench2drive.dataset import Bench2DriveConfig, build_bench2drive_dataset
from moedrive.data.bench2drive.generator import write_clip
from moedrive.data.bench2drive.index import build_index
from moedrive.testing import run_moedrive
from moedrive.types import IMAGE, SPEED, WAYPOINTS

SIZE = (48, 96)


@pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA device is present")
def test_device_cuda_without_gpu_fails_with_one_line() -> None:
    result = run_moedrive("bench", "--device", "cuda", check=False, timeout=300)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        "moedrive bench: error: no CUDA device (torch.cuda.is_available() is False)"
    ]


@pytest.fixture
def cached(tmp_path: Path):
    root = tmp_path / "root"
    for k in range(2):
        write_clip(root, f"Accident_Town01_Route{k}_Weather1", n_frames=31, image_size=(90, 160), seed=k)
    cfg = {"root": str(root), "image_size": list(SIZE), "cache_dir": str(tmp_path / "c"), "index_workers": 0}
    options = Bench2DriveConfig.from_dict(cfg).scan_options
    build_index(root, options=options, cache_size=SIZE, cache_dir=tmp_path / "c", progress=False)
    return build_bench2drive_dataset(cfg, "train")


def test_bytes_dataset_decodes_on_the_device_like_the_cpu_loader(cached) -> None:
    data = CacheBytesDataset(cached)
    assert len(data) == len(cached) == 10
    loader = DataLoader(data, batch_size=4, collate_fn=collate_jpeg, num_workers=0)
    reference = DataLoader(cached, batch_size=4, num_workers=0)
    for batch, ref in zip(loader, reference):
        jpegs = split_jpegs(batch)
        assert batch[JPEG].dtype == torch.uint8 and len(jpegs) == ref[IMAGE].shape[0]
        assert all(bytes(t.numpy()[:2]) == b"\xff\xd8" for t in jpegs)  # each piece is one whole JPEG
        assert batch[JPEG].numel() < ref[IMAGE].numel() / 3  # compact on the wire
        moved = gpu_batch(batch, torch.device("cpu"))
        assert moved[IMAGE].shape == ref[IMAGE].shape and moved[IMAGE].dtype == torch.uint8
        diff = (moved[IMAGE].int() - ref[IMAGE].int()).abs().float()
        assert diff.mean() < 1.0 and diff.max() <= 16  # libjpeg-turbo through torchvision vs through PIL
        torch.testing.assert_close(moved[SPEED], ref[SPEED])
        torch.testing.assert_close(moved[WAYPOINTS], ref[WAYPOINTS])
        assert set(moved) == set(ref)
    assert cached.load_image.__func__ is type(cached).load_image  # the patch was undone


def test_decode_jpeg_batch_and_bad_input(cached) -> None:
    raw = [torch.frombuffer(bytearray(cached._cache.read_bytes(0, r)), dtype=torch.uint8) for r in range(3)]
    images = decode_jpeg_batch(raw, "cpu")
    assert images.shape == (3, 3, *SIZE)
    np.testing.assert_allclose(images[1].float().mean(), cached[1][IMAGE].float().mean(), atol=1.0)
    with pytest.raises(ValueError, match="jpeg frame cache"):
        CacheBytesDataset(build_bench2drive_dataset({**_cfg(cached), "cache": False}, "train"))


def _cfg(dataset) -> dict:
    return {"root": str(dataset.root), "image_size": list(SIZE), "index_workers": 0}


def test_epoch_counts_images_after_the_first_batch_and_trains_on_every_batch(cached, monkeypatch) -> None:
    from moedrive.bench import gpu

    synced: list[object] = []
    monkeypatch.setattr(torch.cuda, "synchronize", synced.append)
    _, cpu_loader = gpu._loaders(cached, list(range(10)), batch_size=4, workers=0)
    stepped: list[int] = []
    rate = gpu._epoch(cpu_loader, lambda b: b, lambda b: stepped.append(b[IMAGE].shape[0]), "cpu")
    assert stepped == [4, 4, 2]  # the first batch is trained on too, before the clock starts
    assert rate > 0 and synced == ["cpu", "cpu"]  # synchronised before and after the timed batches
    assert gpu._epoch(cpu_loader, lambda b: b, None, "cpu") > 0


def test_gpu_targets_take_the_loader_figure_from_the_run() -> None:
    from moedrive.bench.rows import Row
    from moedrive.bench.suite_table import GPU_TARGETS, evaluate_targets

    rows = [Row("gpu-latency", "paper 256x900", 1, "geminus", "single_expert", 2.1, 2.0, "ms/frame", 1.04)]
    targets = evaluate_targets(rows, GPU_TARGETS, {"gpu_train_images_per_s": 2400.0})
    assert list(targets) == list(GPU_TARGETS)
    assert targets["gpu_train_images_per_s"] == {
        "ratio": 2400.0,
        "target": ">= 2500.0",
        "pass": False,
        "title": "paper-config training images/s, loader included",
    }
    assert targets["gpu_geminus_vs_single_latency_b1"]["ratio"] == 1.04
    assert targets["gpu_geminus_vs_single_latency_b1"]["pass"] is True
    assert (
        targets["gpu_head_vs_gru_latency_b1"]["ratio"] is None
        and targets["gpu_head_vs_gru_latency_b1"]["pass"] is None
    )

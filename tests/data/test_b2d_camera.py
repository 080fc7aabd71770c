"""The shared camera preprocessing, the generator's frames, and the throughput probes."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch
from PIL import Image

from moedrive.bench.loader_timing import DecodeTimer, LoaderTimer
from moedrive.data.bench2drive.camera import (
    CorruptJpegError,
    check_jpeg,
    load_camera_jpeg,
    open_camera_jpeg,
    prepare_camera,
    to_chw_tensor,
)
from moedrive.data.bench2drive.generator import frame_image


def _jpeg(tmp_path, size=(90, 160), name="f.jpg"):
    path = tmp_path / name
    Image.fromarray(frame_image(3, 4, size)).save(path, "JPEG", quality=20)
    return path


def test_prepare_camera_resizes_crops_and_refuses_bgra():
    frame = frame_image(0, 0, (90, 160))
    out = prepare_camera(frame, (45, 80))
    assert out.shape == (45, 80, 3) and out.dtype == np.uint8
    np.testing.assert_array_equal(prepare_camera(frame, (90, 160)), frame)  # same size: untouched
    np.testing.assert_array_equal(prepare_camera(frame, (20, 30), crop=(10, 30, 40, 70)), frame[10:30, 40:70])
    np.testing.assert_array_equal(prepare_camera(Image.fromarray(frame), (45, 80)), out)
    with pytest.raises(ValueError, match="BGRA"):
        prepare_camera(np.zeros((90, 160, 4), np.uint8), (45, 80))
    with pytest.raises(ValueError, match="does not fit"):
        prepare_camera(frame, (45, 80), crop=(0, 100, 0, 10))


def test_training_jpeg_path_equals_the_agent_path_without_reduction(tmp_path):
    path = _jpeg(tmp_path)
    decoded = np.asarray(Image.open(path).convert("RGB"))  # what an agent would hand over, as an array
    for size, crop in (((256, 900), None), ((64, 120), None), ((40, 60), (10, 70, 20, 140))):
        np.testing.assert_array_equal(load_camera_jpeg(path, size, crop), prepare_camera(decoded, size, crop))
    chw = to_chw_tensor(open_camera_jpeg(path, (64, 120)))
    assert chw.shape == (3, 64, 120) and chw.is_contiguous()
    assert torch.equal(chw, to_chw_tensor(load_camera_jpeg(path, (64, 120))))


def test_reduced_scale_decode_is_close_to_the_full_decode(tmp_path):
    path = _jpeg(tmp_path, size=(360, 640))
    fast = load_camera_jpeg(path, (90, 160)).astype(int)  # libjpeg 1/4 scale, then no resize
    full = prepare_camera(np.asarray(Image.open(path).convert("RGB")), (90, 160)).astype(int)
    assert fast.shape == full.shape and np.abs(fast - full).mean() < 4.0


def test_jpeg_checks_name_truncation_and_garbage(tmp_path):
    path = _jpeg(tmp_path)
    assert check_jpeg(path) == (160, 90)
    data = path.read_bytes()
    (tmp_path / "cut.jpg").write_bytes(data[: len(data) // 2])
    (tmp_path / "png.jpg").write_bytes(_png_bytes())
    for name, message in (("cut.jpg", "truncated"), ("png.jpg", "not a JPEG")):
        with pytest.raises(CorruptJpegError, match=f"{name}.*{message}"):
            check_jpeg(tmp_path / name)
        with pytest.raises(CorruptJpegError, match=name):
            load_camera_jpeg(tmp_path / name, (45, 80))


def _png_bytes() -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(np.zeros((4, 4, 3), np.uint8)).save(buffer, "PNG")
    return buffer.getvalue()


def test_throughput_probes_report_samples_per_second(make_clip):
    make_clip("Accident_Town01_Route1_Weather1")
    cfg = {"image_size": [16, 32], "index_workers": 0}
    with LoaderTimer(make_clip.root, "train", 1, batch_size=2, n_batches=3, cfg=cfg) as timer:
        loader = timer.epoch()
    with DecodeTimer(make_clip.root, "train", 0, n_images=6, cfg=cfg) as timer:
        decode = timer.run()
    assert loader["samples"] == 6 and loader["samples_per_s"] > 0 and loader["source"] == "jpeg"
    assert decode["samples"] == 6 and decode["samples_per_s"] > 0 and decode["image_size"] == [16, 32]


def test_loader_and_decode_bound_alternate_over_the_same_frames(make_clip):
    from moedrive.bench.loader_timing import compare_loader_to_decode

    make_clip("Accident_Town01_Route1_Weather1")
    cfg = {"image_size": [16, 32], "index_workers": 0}
    lines: list[str] = []
    results = compare_loader_to_decode(make_clip.root, "train", 1, 2, 3, 3, cfg=cfg, log=lines.append)
    assert set(results) == {"loader", "decode_bound"}
    assert len(results["loader"]) == len(results["decode_bound"]) == 3 and len(lines) == 3
    for loader, decode in zip(results["loader"], results["decode_bound"]):
        assert loader["samples"] == decode["samples"] == 6
        # the worker processes' CPU time over the timed window, not this process's
        assert loader["cpu_seconds"] > 0 and decode["cpu_seconds"] > 0
        assert loader["source"] == "jpeg" and decode["source"] == "jpeg"

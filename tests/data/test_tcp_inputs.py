"""TCP's inputs: the three-camera panorama (``camera: tcp_three``) and training-time image augmentation."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from PIL import Image

from moedrive.cli.data import main
from moedrive.data.augment import TcpAugment, tcp_augment_params, tcp_pipeline
from moedrive.data.bench2drive import build_bench2drive_dataset
from moedrive.data.bench2drive.camera import prepare_camera, stitch_tcp_three, tcp_three_columns
from moedrive.data.bench2drive.generator import write_clip
from moedrive.data.synthetic import SyntheticConfig, SyntheticDrivingDataset

CLIP = "Accident_Town01_Route1_Weather1"
SIDES = {"rgb_front_left": 5, "rgb_front_right": 9}  # camera folder -> seed (a different picture)


def _dataset(root, split="train", **cfg):
    config = {"root": str(root), "image_size": [16, 32], "index_workers": 0, "cache": False, **cfg}
    return build_bench2drive_dataset(config, split)


def test_tcp_columns_are_tcps_for_bench2drive_frames():
    assert tcp_three_columns(1600) == ((0, 1400), (200, 1400), (200, 1600))
    frames = [np.full((9, 1600, 3), v, np.uint8) for v in (10, 20, 30)]
    panorama = stitch_tcp_three(*frames)
    assert panorama.shape == (9, 4000, 3)
    assert (panorama[:, :1400] == 10).all() and (panorama[:, 1400:2600] == 20).all()
    assert (panorama[:, 2600:] == 30).all()
    with pytest.raises(ValueError, match="one size"):
        stitch_tcp_three(frames[0], frames[1][:, :800], frames[2])


def test_tcp_three_stitches_left_front_right_then_resizes(tmp_path, capsys):
    root = tmp_path / "root"
    for camera, seed in SIDES.items():
        write_clip(root, CLIP, n_frames=30, image_size=(18, 32), seed=seed, camera=camera, teacher=False)
    clip = write_clip(root, CLIP, n_frames=30, image_size=(18, 32), seed=0)  # front + annotations + teacher
    dataset = _dataset(root, camera="tcp_three", image_size=[16, 60])
    assert len(dataset) == 4
    for k in range(4):
        left, front, right = (
            np.asarray(Image.open(clip / f"camera/{c}/{k:05d}.jpg").convert("RGB"))
            for c in ("rgb_front_left", "rgb_front", "rgb_front_right")
        )
        panorama = stitch_tcp_three(left, front, right)
        assert panorama.shape == (18, 28 + 24 + 28, 3)  # 32-px frames: the 1400/1200/1400 of 1600 scaled
        expected = torch.from_numpy(prepare_camera(panorama, (16, 60))).permute(2, 0, 1)
        assert torch.equal(dataset[k]["image"], expected)
    assert dataset.image_paths(0)[0].endswith("camera/rgb_front_left/00000.jpg")
    front_only = _dataset(root)  # the default stays the front camera
    assert torch.equal(
        front_only[0]["image"],
        torch.from_numpy(
            prepare_camera(np.asarray(Image.open(clip / "camera/rgb_front/00000.jpg")), (16, 32))
        ).permute(2, 0, 1),
    )
    # a clip without the side cameras is a named skip under tcp_three, a good clip for the front camera
    other = "Accident_Town01_Route2_Weather1"
    write_clip(root, other, n_frames=30, image_size=(18, 32))
    assert main(["index", str(root), "--camera", "tcp_three", "--workers", "0", "--no-progress"]) == 0
    skipped = json.loads((root / "index_summary.json").read_text())["skipped"]
    assert [(s["clip"], s["reason"], s["file"]) for s in skipped] == [
        (other, "missing_image", "camera/rgb_front_left")
    ]


def test_augmentation_changes_train_images_only_and_is_seeded(make_clip):
    make_clip(CLIP)

    def images(split: str, augment: bool, seed: int = 0, passes: int = 6) -> torch.Tensor:
        dataset = _dataset(
            make_clip.root, split, augment=augment, val_clips=[CLIP] if split != "train" else None
        )
        torch.manual_seed(seed)
        return torch.stack([dataset[k]["image"] for _ in range(passes) for k in range(len(dataset))])

    plain, on, again = images("train", False), images("train", True), images("train", True)
    assert on.dtype == torch.uint8 and on.shape == plain.shape
    assert torch.equal(on, again)  # same seed, same augmentation
    changed = [not torch.equal(a, b) for a, b in zip(on, plain)]
    assert 0 < sum(changed) < len(changed)  # TCP applies each op with probability 0.05 at the start
    assert torch.equal(images("train", False, seed=1), plain)  # off: the images as stored
    for split in ("val", "test"):
        assert torch.equal(images(split, True), images(split, False))  # never augmented


def test_tcp_schedule_and_ops_stay_in_range():
    start = tcp_augment_params(0)
    assert (start.frequency, start.per_channel, start.blur, start.add) == (0.05, 0.0, 0.5, 10.0)
    assert start.dropout == pytest.approx(0.0385666, abs=1e-6) and start.multiply == (1.0, 1.0)
    later = tcp_augment_params(32 * 100000)
    assert later.frequency == pytest.approx(0.55) and later.blur == 1.0 and later.add == pytest.approx(20.0)
    strong = dataclasses.replace(later, frequency=1.0, per_channel=0.5)
    torch.manual_seed(0)
    image = (torch.rand(3, 24, 40) * 255).to(torch.uint8)
    out = tcp_pipeline(strong)(image.clone())
    assert out.dtype == torch.uint8 and out.shape == image.shape and not torch.equal(out, image)
    augmenter = TcpAugment()
    for _ in range(3):
        augmenter(image)
    assert augmenter.images_read == 3
    with pytest.raises(ValueError, match="uint8"):
        augmenter(image.float())


def test_synthetic_augment_duplicate_and_sample_counts():
    base = {"num_samples": {"train": 200, "val": 50, "test": 50}, "image_size": [16, 32], "seed": 3}
    plain = SyntheticDrivingDataset(SyntheticConfig(**base), "train")
    torch.manual_seed(0)
    augmented = SyntheticDrivingDataset(SyntheticConfig(**base, augment=True), "train")
    assert any(not torch.equal(augmented[k]["image"], plain[k]["image"]) for k in range(200))
    val = SyntheticDrivingDataset(SyntheticConfig(**base, augment=True), "val")
    assert all(torch.equal(val[k]["image"], val.image[k]) for k in range(50))
    doubled = SyntheticDrivingDataset(SyntheticConfig(**base, label_rule="duplicate"), "train")
    overlap = int((plain.scenario_multi.sum(1) == 2).sum())
    assert overlap > 0 and len(doubled) == 200 + overlap
    labels = sorted(int(doubled[k]["scenario"]) for k in range(len(doubled)))
    assert labels == sorted(int(s) for row in plain.scenario_multi for s in torch.nonzero(row).flatten())
    for key, value, message in [
        (
            "num_samples",
            {"train": 0, "val": 5, "test": 5},
            r"data\.dataset\.num_samples\.train=0: must be > 0",
        ),
        ("num_samples", {"train": 5, "val": -2, "test": 5}, r"num_samples\.val=-2: must be > 0"),
        ("image_size", [0, 8], r"data\.dataset\.image_size=\[0, 8\]"),
        ("label_rule", "both", r"data\.dataset\.label_rule='both'"),
    ]:
        with pytest.raises(ValueError, match=message):
            SyntheticDrivingDataset(SyntheticConfig(**{**base, key: value}), "train")

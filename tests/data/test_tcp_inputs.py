"""TCP's inputs: the three-camera panorama (``camera: tcp_three``) and training-time image augmentation.

The ``tcp_three`` reference is :func:`zoo_data_image`, a re-implementation of Bench2DriveZoo's training loader
(branch ``tcp/admlp``, ``TCP/data.py``, ``CARLA_Data.__getitem__``) written from its source; moedrive's dataset,
its frame cache and the CARLA agent's shared steps are compared with it byte for byte.
"""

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
from moedrive.data.bench2drive.camera import (
    TCP_THREE_RESIZE,
    prepare_camera,
    prepare_tcp_three,
    resize_tcp_panorama,
    stitch_tcp_three,
    tcp_three_columns,
)
from moedrive.data.bench2drive.dataset import Bench2DriveConfig
from moedrive.data.bench2drive.generator import write_clip
from moedrive.data.bench2drive.index import build_index
from moedrive.data.synthetic import SyntheticConfig, SyntheticDrivingDataset

CLIP = "Accident_Town01_Route1_Weather1"
SIDES = {"rgb_front_left": 5, "rgb_front_right": 9}  # camera folder -> seed (a different picture)
TCP_NAMES = ("rgb_front_left", "rgb_front", "rgb_front_right")


def zoo_resize(panorama: np.ndarray, size: tuple[int, int] = (256, 900)) -> np.ndarray:
    """data.py's resize: HWC uint8 -> permuted NCHW float, torch bilinear (align_corners=False), ``.byte()``."""
    x = torch.from_numpy(panorama).permute(2, 0, 1).unsqueeze(0).float()
    x = torch.nn.functional.interpolate(x, size=size, mode="bilinear", align_corners=False)
    return x.squeeze(0).permute(1, 2, 0).byte().numpy()


def zoo_data_image(img_path: str) -> np.ndarray:
    """``CARLA_Data.__getitem__``'s ``front_img`` before ``_im_transform``, from the front camera's JPEG path: the
    side cameras by path replacement, ``np.array(Image.open(...))`` (no re-encode), the three crops,
    left-front-right concatenation, the resize to 256x900."""
    front_img = np.array(Image.open(img_path))
    front_left_img = np.array(Image.open(img_path.replace("rgb_front", "rgb_front_left")))
    front_right_img = np.array(Image.open(img_path.replace("rgb_front", "rgb_front_right")))
    front_img = front_img[:, 200:1400, :]
    front_left_img = front_left_img[:, :1400, :]
    front_right_img = front_right_img[:, 200:, :]
    return zoo_resize(np.concatenate((front_left_img, front_img, front_right_img), axis=1))


def _noisy_frame(seed: int) -> np.ndarray:
    """A 1600x900 picture with ramps and noise (what separates an antialiased resize from TCP's)."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:900, 0:1600]
    base = np.stack([(x * 0.2 + 40 * seed) % 256, (y * 0.3) % 256, ((x + y) * 0.1) % 256], -1)
    return np.clip(base + rng.normal(0, 25, base.shape), 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def tcp_tree(tmp_path_factory):
    """One clip, two samples, Bench2Drive-sized (1600x900, quality 20) JPEGs for all three cameras."""
    root = tmp_path_factory.mktemp("tcp") / "root"
    clip = write_clip(root, CLIP, n_frames=28, image_frames=[], seed=0)
    for k, camera in enumerate(("rgb_front_left", "rgb_front", "rgb_front_right")):
        (clip / "camera" / camera).mkdir(parents=True, exist_ok=True)
        for frame in (0, 1):
            Image.fromarray(_noisy_frame(3 * frame + k)).save(
                clip / f"camera/{camera}/{frame:05d}.jpg", "JPEG", quality=20
            )
    return root


def _config(root, **cfg):
    return {"root": str(root), "image_size": [16, 32], "index_workers": 0, "cache": False, **cfg}


def _dataset(root, split="train", **cfg):
    return build_bench2drive_dataset(_config(root, **cfg), split)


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
        expected = torch.from_numpy(zoo_resize(panorama, (16, 60))).permute(2, 0, 1)  # TCP's resize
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


def test_tcp_three_training_image_is_the_zoo_data_loaders(tcp_tree, tmp_path, caplog):
    """Bench2Drive-sized frames: the dataset's image equals data.py's, decoded and through the frame cache."""
    cfg = {"camera": "tcp_three", "image_size": [256, 900]}
    dataset = _dataset(tcp_tree, **cfg)
    assert len(dataset) == 2
    expected = []
    for k in range(2):
        left, front, right = dataset.image_paths(k)
        assert front.endswith(f"camera/rgb_front/{k:05d}.jpg")
        zoo = zoo_data_image(front)
        assert zoo.shape == (256, 900, 3) and zoo.dtype == np.uint8
        image = dataset[k]["image"]
        assert image.dtype == torch.uint8 and image.shape == (3, 256, 900)
        np.testing.assert_array_equal(image.permute(1, 2, 0).numpy(), zoo)
        expected.append(zoo)
        # PIL's antialiased bilinear (the front camera's resize) gives other pixels: the comparison has teeth
        frames = [np.asarray(Image.open(p)) for p in (left, front, right)]
        pil = prepare_camera(stitch_tcp_three(*frames), (256, 900)).astype(int)
        assert np.abs(pil - zoo.astype(int)).mean() > 3.0

    # the frame cache (lossless format) stores the same pixels, and says which resize made them
    options = Bench2DriveConfig.from_dict(_config(tcp_tree, **cfg)).scan_options
    cache_dir = tmp_path / "cache"
    index, _ = build_index(
        tcp_tree,
        options=options,
        cache_size=(256, 900),
        cache_format="raw",
        cache_dir=cache_dir,
        progress=False,
    )
    cached = _dataset(tcp_tree, cache=True, cache_dir=str(cache_dir), **cfg)
    assert cached._cache is not None and cached._cache.meta["resize"] == TCP_THREE_RESIZE
    for k in range(2):
        np.testing.assert_array_equal(cached[k]["image"].permute(1, 2, 0).numpy(), expected[k])
    # a tcp_three cache without the resize record (written with PIL's resize) is not reused
    meta_path = cached._cache.directory / "meta.json"
    meta = json.loads(meta_path.read_text())
    del meta["resize"]
    meta_path.write_text(json.dumps(meta))
    with caplog.at_level("WARNING"):
        assert _dataset(tcp_tree, cache=True, cache_dir=str(cache_dir), **cfg)._cache is None
    assert "resize=None (want 'torch-bilinear-byte')" in caplog.text


def test_agent_and_data_share_the_tcp_three_resize(tcp_tree):
    """The agent's tcp_three image without its JPEG step is the data side's image of the same frames; a crop
    (panorama coordinates) comes before TCP's resize; bad inputs are refused in one line."""
    from moedrive.agents.bench2drive_agent import tcp_three_image

    clip = tcp_tree / CLIP / "camera"
    left, front, right = (np.asarray(Image.open(clip / f"{c}/00000.jpg")) for c in TCP_NAMES)
    data = prepare_tcp_three(left, front, right, (256, 900))
    np.testing.assert_array_equal(data, zoo_data_image(str(clip / "rgb_front/00000.jpg")))
    bgra = [
        np.concatenate([f[..., ::-1], np.full((*f.shape[:2], 1), 255, np.uint8)], -1)
        for f in (front, left, right)
    ]
    np.testing.assert_array_equal(tcp_three_image(*bgra, jpeg_quality=None), data)
    panorama = np.concatenate((left[:, :1400], front[:, 200:1400], right[:, 200:]), axis=1)
    cropped = prepare_tcp_three(left, front, right, (64, 200), crop=(100, 800, 1000, 3000))
    np.testing.assert_array_equal(
        cropped, zoo_resize(np.ascontiguousarray(panorama[100:800, 1000:3000]), (64, 200))
    )
    same_size = resize_tcp_panorama(panorama[:64, :200], (64, 200))  # scale 1: the pixels unchanged
    np.testing.assert_array_equal(same_size, panorama[:64, :200])
    with pytest.raises(ValueError, match=r"does not fit a 4000x900 frame"):
        prepare_tcp_three(left, front, right, (64, 200), crop=(0, 901, 0, 10))
    with pytest.raises(ValueError, match=r"uint8 \[H, W, 3\], got float32"):
        resize_tcp_panorama(panorama.astype(np.float32), (64, 200))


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

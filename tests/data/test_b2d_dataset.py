"""Bench2DriveDataset on generated clips: batch contract, closed-form waypoints, teacher offset, labels."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from moedrive.data import build_dataset
from moedrive.data.bench2drive import (
    Bench2DriveDataset,
    ConfigError,
    EmptySplitError,
    build_bench2drive_dataset,
)
from moedrive.data.bench2drive.generator import Motion, expert_output

VAL_CLIP = "Accident_Town05_Route218_Weather10"  # one of the 50 official validation clips
SMALL_SIZE = [16, 32]  # image_size for the 18x32 generated frames


def _dataset(root, split="train", **cfg) -> Bench2DriveDataset:
    return build_bench2drive_dataset(
        {"root": str(root), "image_size": SMALL_SIZE, "index_workers": 0, **cfg}, split
    )


def test_sample_follows_the_batch_contract(make_clip):
    make_clip("Accident_Town01_Route1_Weather1")
    sample = _dataset(make_clip.root)[0]
    expected = {
        "image": (torch.uint8, (3, 16, 32)),
        "speed": (torch.float32, ()),
        "target_point": (torch.float32, (2,)),
        "command": (torch.float32, (6,)),
        "waypoints": (torch.float32, (4, 2)),
        "scenario": (torch.int64, ()),
        "scenario_multi": (torch.bool, (5,)),
        "teacher_feature": (torch.float32, (1536,)),
        "teacher_value": (torch.float32, (1,)),
    }
    assert {k: (v.dtype, tuple(v.shape)) for k, v in sample.items()} == expected
    dataset = _dataset(make_clip.root)
    batch = next(iter(DataLoader(dataset, batch_size=4, sampler=[3, 0, 2, 1])))  # batched __getitems__
    assert batch["image"].shape == (4, 3, 16, 32) and batch["scenario_multi"].shape == (4, 5)
    for key, value in batch.items():
        assert torch.equal(value, torch.stack([dataset[k][key] for k in (3, 0, 2, 1)])), key


def test_waypoints_and_target_match_the_closed_form_arc(make_clip):
    motion = Motion(x0=12.0, y0=-40.0, theta0=2.0, speed=8.0, yaw_rate=0.15)  # turning right
    make_clip("Accident_Town01_Route1_Weather1", motion=motion, n_frames=40)
    dataset = _dataset(make_clip.root, teacher=False)
    assert len(dataset) == 14  # 40 annotations -> length 39 -> frames [0, 14)
    radius = motion.speed / motion.yaw_rate
    times = np.array([0.5, 1.0, 1.5, 2.0])
    arc = np.stack(
        [radius * np.sin(motion.yaw_rate * times), radius * (1 - np.cos(motion.yaw_rate * times))], -1
    )
    for k in (0, 7, 13):
        sample = dataset[k]
        np.testing.assert_allclose(sample["waypoints"].numpy(), arc, atol=1e-4)
        t = 3.0  # the generator's target point sits 3 s ahead on the path
        target = [radius * math.sin(motion.yaw_rate * t), radius * (1 - math.cos(motion.yaw_rate * t))]
        np.testing.assert_allclose(sample["target_point"].numpy(), target, atol=1e-4)
        assert sample["speed"].item() == pytest.approx(8.0)
    assert dataset[0]["command"].tolist() == [0, 0, 0, 1, 0, 0]  # VOID (-1) -> LANEFOLLOW -> index 3
    assert dataset[1]["command"].tolist() == [0, 1, 0, 0, 0, 0]  # RIGHT (2) -> index 1
    assert torch.all(dataset[3]["waypoints"][:, 1] > 0)  # a right turn bends the path to the right


def test_teacher_target_of_frame_i_is_npz_i_which_holds_expert_step_i_plus_1(make_clip):
    make_clip("Accident_Town01_Route1_Weather1", seed=5)
    dataset = _dataset(make_clip.root)
    for frame in (0, 1, 3):
        sample = dataset[frame]
        expected = expert_output(5, frame + 1)  # written by the collector under index (frame + 1) - 1
        assert sample["teacher_value"].item() == pytest.approx(0.01 * (frame + 1))
        np.testing.assert_array_equal(sample["teacher_feature"].numpy(), expected[:1536])


@pytest.mark.parametrize(
    ("name", "multi", "last", "first"),
    [
        ("EnterActorFlow_Town01_Route1_Weather1", [1, 0, 0, 0, 1], 4, 0),  # Merging + TrafficSign
        ("PedestrianCrossing_Town01_Route1_Weather1", [0, 0, 1, 0, 1], 4, 2),  # EmergencyBrake + TrafficSign
        ("InvadingTurn_Town01_Route1_Weather1", [0, 0, 0, 1, 0], 3, 3),
        ("TJunction_Town01_Route1_Weather1", [0, 0, 0, 0, 1], 4, 4),
    ],
)
def test_scenario_labels_multi_hot_and_every_rule(make_clip, name, multi, last, first):
    make_clip(name)  # 30 annotations: 4 sample frames
    sample = _dataset(make_clip.root, label_rule="last")[0]
    assert sample["scenario_multi"].tolist() == [bool(v) for v in multi]
    assert sample["scenario"].item() == last
    assert _dataset(make_clip.root, label_rule="first")[0]["scenario"].item() == first
    # duplicate (the default): one train sample per (frame, label), entries of a frame side by side
    labels = [k for k, v in enumerate(multi) if v]
    train = _dataset(make_clip.root)
    assert len(train) == 4 * len(labels)
    assert [int(train[k]["scenario"]) for k in range(len(train))] == labels * 4
    assert [int(f) for f in train._frame] == [f for f in range(4) for _ in labels]
    for k in range(len(train)):  # the same frame under each label: same image, waypoints, multi-hot
        same = train[(k // len(labels)) * len(labels)]
        for key in ("image", "waypoints", "scenario_multi", "teacher_feature"):
            assert torch.equal(train[k][key], same[key]), key


def test_duplicate_counts_each_frame_once_in_evaluation(make_clip):
    make_clip(VAL_CLIP)  # Accident: Overtaking only
    official_overlap = "SignalizedJunctionRightTurn_Town03_Route1_Weather1"  # Merging + TrafficSign
    make_clip(official_overlap)
    val = _dataset(make_clip.root, "val", val_clips=[VAL_CLIP, official_overlap])
    assert len(val) == 8  # 2 clips x 4 frames, each once
    assert sorted(int(val[k]["scenario"]) for k in range(8)) == [1] * 4 + [4] * 4  # strict label: last
    assert int(sum(val[k]["scenario_multi"].sum() for k in range(8))) == 4 + 8  # any-label: both
    train = _dataset(make_clip.root, val_clips=[VAL_CLIP])
    assert len(train) == 8 and sorted({int(train[k]["scenario"]) for k in range(8)}) == [0, 4]
    assert len(_dataset(make_clip.root, max_samples=3, val_clips=[VAL_CLIP])) == 3
    with pytest.raises(ConfigError, match="label_rule"):
        _dataset(make_clip.root, label_rule="both")


def test_splits_by_the_official_list_and_test_is_val(make_clip):
    make_clip(VAL_CLIP)
    make_clip("Accident_Town01_Route1_Weather1")
    make_clip("Accident_Town01_Route2_Weather1")
    train, val, test = (_dataset(make_clip.root, s) for s in ("train", "val", "test"))
    assert (len(train), len(val), len(test)) == (8, 4, 4)
    assert {train.clip_names[c] for c in train._clip} == {
        "Accident_Town01_Route1_Weather1",
        "Accident_Town01_Route2_Weather1",
    }
    assert torch.equal(val[2]["waypoints"], test[2]["waypoints"])
    other = _dataset(make_clip.root, "val", val_clips=["Accident_Town01_Route2_Weather1"])
    assert len(other) == 4 and other.clip_names[other._clip[0]] == "Accident_Town01_Route2_Weather1"
    assert (
        len(
            build_dataset(
                {"name": "bench2drive", "root": str(make_clip.root), "image_size": SMALL_SIZE}, "val"
            )
        )
        == 4
    )


def test_empty_split_and_config_errors_are_clear(make_clip, tmp_path):
    make_clip("Accident_Town01_Route1_Weather1")
    with pytest.raises(EmptySplitError, match="split 'val'.*no samples"):
        _dataset(make_clip.root, "val")
    with pytest.raises(ConfigError, match="needs 'root'"):
        build_bench2drive_dataset({}, "train")
    with pytest.raises(ConfigError, match="does not exist"):
        build_bench2drive_dataset({"root": str(tmp_path / "nowhere")}, "train")
    with pytest.raises(ConfigError, match="did you mean 'image_size'"):
        _dataset(make_clip.root, image_szie=[8, 8])
    with pytest.raises(ConfigError, match="nan_heading"):
        _dataset(make_clip.root, nan_heading="ignore")
    with pytest.raises(ConfigError, match=r"data\.dataset\.max_samples=0: must be > 0"):
        _dataset(make_clip.root, max_samples=0)
    with pytest.raises(ConfigError, match=r"data\.dataset\.image_size=\[0, 8\]"):
        _dataset(make_clip.root, image_size=[0, 8])
    with pytest.raises(ConfigError, match="unknown split"):
        _dataset(make_clip.root, "training")


def test_max_samples_spreads_over_the_split(make_clip):
    for k in range(3):
        make_clip(f"Accident_Town01_Route{k}_Weather1", n_frames=40)  # 14 samples each
    full, capped = _dataset(make_clip.root), _dataset(make_clip.root, max_samples=6)
    assert len(full) == 42 and len(capped) == 6
    assert sorted(set(capped._clip.tolist())) == [0, 1, 2]


def test_subsets_keep_only_their_clips_in_every_split(make_clip):
    make_clip("Accident_Town01_Route1_Weather1", n_frames=40)  # overtaking
    make_clip("HighwayCutIn_Town01_Route2_Weather1", n_frames=40)  # merging
    make_clip("SignalizedJunctionLeftTurn_Town01_Route3_Weather1", n_frames=40)  # merging and traffic_sign
    one = {"label_rule": "last"}  # one sample per frame (``duplicate`` repeats the two-subset clip's frames)
    assert len(_dataset(make_clip.root, **one)) == 42
    merging = _dataset(make_clip.root, subsets=["merging"], **one)
    assert len(merging) == 28 and sorted(set(merging._clip.tolist())) == [1, 2]
    assert len(_dataset(make_clip.root, subsets=["overtaking", "traffic_sign"], **one)) == 28
    with pytest.raises(EmptySplitError, match=r"subsets \['give_way'\]"):
        _dataset(make_clip.root, subsets=["give_way"])
    for bad in (["merge"], [], "merging"):
        with pytest.raises(ConfigError, match=r"data\.dataset\.subsets="):
            _dataset(make_clip.root, subsets=bad)


def test_dataset_pickles_without_its_memory_maps(make_clip):
    make_clip("Accident_Town01_Route1_Weather1")
    dataset = _dataset(make_clip.root)
    first = dataset[1]
    clone = pickle.loads(pickle.dumps(dataset))
    assert len(pickle.dumps(dataset)) < 100_000  # the 1536-d teacher features stay on disk
    for key, value in clone[1].items():
        assert torch.equal(value, first[key]), key


def test_negative_and_out_of_range_indices(make_clip):
    make_clip("Accident_Town01_Route1_Weather1")
    dataset = _dataset(make_clip.root)
    assert torch.equal(dataset[-1]["teacher_value"], dataset[len(dataset) - 1]["teacher_value"])
    with pytest.raises(IndexError):
        dataset[len(dataset)]

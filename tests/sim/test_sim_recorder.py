"""Recorded clips: Bench2Drive layout and keys, determinism, and the moedrive Bench2Drive reader on them."""

from __future__ import annotations

import gzip
import json
import math

import numpy as np
from PIL import Image

from moedrive.sim.recorder import MIN_FRAMES, record_route
from moedrive.sim.scenarios import RouteSpec

SPEC_KEYS = {"x", "y", "theta", "speed", "x_target", "y_target", "next_command", "only_ap_brake"}


def read_anno(path) -> dict:
    return json.loads(gzip.decompress(path.read_bytes()))


def test_clip_layout_and_annotation_keys(recorded_clips):
    root, summary = recorded_clips
    assert summary["clips"] == 2 and not summary["expert_failures"]
    clip = root / "SimCutIn_Town01_Route10000_Weather0"
    annos = sorted((clip / "anno").glob("*.json.gz"))
    frames = sorted((clip / "camera" / "rgb_front").glob("*.jpg"))
    assert len(annos) == len(frames) >= MIN_FRAMES
    assert [p.name for p in annos[:2]] == ["00000.json.gz", "00001.json.gz"]
    assert [p.name for p in frames[:2]] == ["00000.jpg", "00001.jpg"]
    first = read_anno(annos[0])
    assert set(first) >= SPEC_KEYS and first["only_ap_brake"] is False
    assert first["next_command"] in (1, 2, 3, 4, 5, 6)
    assert not (clip / "expert_assessment").exists()
    with Image.open(frames[0]) as image:
        assert image.size == (128, 64) and image.mode == "RGB"
    # Consecutive frames are 0.1 s apart and the ego heading agrees with its motion.
    a, b = read_anno(annos[10]), read_anno(annos[11])
    assert math.isclose(b["sim_time"] - a["sim_time"], 0.1, abs_tol=1e-6)
    phi = a["theta"] - math.pi / 2
    motion = np.array([b["x"] - a["x"], b["y"] - a["y"]])
    assert motion @ np.array([math.cos(phi), math.sin(phi)]) > 0.5
    clip_dirs = sorted(p.name for p in root.iterdir() if p.name.endswith("_Weather0"))
    assert (root / "train_clips.txt").read_text().split() == clip_dirs


def test_same_seed_gives_identical_files(tmp_path):
    spec = RouteSpec("SimLeaderHardBrake", seed=4004, route_id=40004)
    for name in ("a", "b"):
        assert record_route(spec, tmp_path / name)["kept"]
    clip_a, clip_b = tmp_path / "a" / spec.clip_name, tmp_path / "b" / spec.clip_name
    files_a = sorted(p.relative_to(clip_a) for p in clip_a.rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(clip_b) for p in clip_b.rglob("*") if p.is_file())
    assert files_a == files_b and len(files_a) > 2 * MIN_FRAMES
    for rel in files_a:
        assert (clip_a / rel).read_bytes() == (clip_b / rel).read_bytes(), rel


def test_failed_expert_routes_are_not_written(tmp_path, monkeypatch):
    import moedrive.sim.recorder as recorder

    class Standing:
        needs_image = False
        name = "standing"

        def reset(self):
            pass

        def act(self, obs):
            return np.zeros((4, 2))

    monkeypatch.setattr(recorder, "ExpertPolicy", Standing)
    result = record_route(RouteSpec("SimCutIn", seed=0, route_id=10000), tmp_path)
    assert not result["kept"] and "expert failed" in result["reason"]
    assert not (tmp_path / "SimCutIn_Town01_Route10000_Weather0").exists()


def test_the_bench2drive_reader_trains_on_the_clips(recorded_clips):
    from moedrive.data.bench2drive import build_bench2drive_dataset

    root, _ = recorded_clips
    val = root / "val_clips.txt"
    val.write_text("SimSpeedLimit_Town01_Route90000_Weather0\n")
    config = {
        "root": str(root),
        "image_size": [64, 128],
        "teacher": False,
        "scenario_table": "embedded",
        "val_clips": str(val),
        "cache": False,
    }
    train = build_bench2drive_dataset(config, "train")
    sample = train[0]
    n_frames = len(list((root / "SimCutIn_Town01_Route10000_Weather0" / "anno").glob("*.json.gz")))
    assert len(train) == n_frames - 1 - 25
    assert tuple(sample["image"].shape) == (3, 64, 128) and tuple(sample["waypoints"].shape) == (4, 2)
    waypoints = sample["waypoints"].numpy()
    # The cut-in route starts at 11 m/s straight down the lane: labels go forward ~5.5 m per 0.5 s, no sideways.
    np.testing.assert_allclose(waypoints[:, 0], 5.5 * np.arange(1, 5), atol=0.6)
    assert np.abs(waypoints[:, 1]).max() < 0.2
    assert sample["target_point"][0] > 20.0 and int(sample["scenario"]) == 0  # merging
    validation = build_bench2drive_dataset(config, "val")
    assert int(validation[0]["scenario"]) == 4  # traffic sign

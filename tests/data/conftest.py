"""Fixtures for the Bench2Drive data-path tests: tiny generated trees, and a 1000-clip tree shaped like the
official Bench2Drive-base split."""

from __future__ import annotations

import os
import shutil
import tempfile
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path

import pytest

from moedrive.data.bench2drive.clips import official_val_clips
from moedrive.data.bench2drive.generator import write_clip, write_dataset
from moedrive.subsets import SCENARIO_TYPE_SUBSETS

TINY = (18, 32)  # (H, W) of generated frames: decoding cost is not what these tests are about

# Training clips per subset combination, chosen so that the per-subset train counts are the official
# Merging 306, Overtaking 230, EmergencyBrake 271, GiveWay 30, TrafficSign 376 over 950 clips (1213 entries):
# Merging = 156 + 150, EmergencyBrake = 158 + 113, TrafficSign = 150 + 113 + 113.
OFFICIAL_TRAIN_BY_SUBSETS = {(0,): 156, (0, 4): 150, (1,): 230, (2,): 158, (2, 4): 113, (3,): 30, (4,): 113}
OFFICIAL_COUNTS = {
    "train": {"merging": 306, "overtaking": 230, "emergency_brake": 271, "give_way": 30, "traffic_sign": 376},
    "val": {"merging": 16, "overtaking": 11, "emergency_brake": 15, "give_way": 2, "traffic_sign": 20},
}
_TOWNS = ("01", "02", "03", "04", "05", "06", "07", "10HD", "11", "12", "13", "15")


def official_like_clip_names() -> list[str]:
    """The 50 official validation clips plus 950 plausible training names with the official subset counts."""
    by_subsets: dict[tuple[int, ...], list[str]] = defaultdict(list)
    for scenario_type, subsets in sorted(SCENARIO_TYPE_SUBSETS.items()):
        by_subsets[subsets].append(scenario_type)
    names, route = [], 2000  # official route ids are below 1400: no name can collide with a validation clip
    for subsets, total in OFFICIAL_TRAIN_BY_SUBSETS.items():
        types = by_subsets[subsets]
        for k in range(total):
            scenario_type = types[k % len(types)]
            names.append(
                f"{scenario_type}_Town{_TOWNS[route % len(_TOWNS)]}_Route{route}_Weather{route % 27}"
            )
            route += 1
    return sorted(official_val_clips()) + names


@pytest.fixture(scope="session")
def official_tree(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """1000 minimal valid clips (27 annotations = exactly one sample, at frame 0), hard-linked from one.

    Written to a tmpfs when there is one and removed afterwards: on a disk-backed tmp, deleting 30k hard links
    (which pytest does for old temp folders) costs far more than writing them.
    """
    shm = Path("/dev/shm")
    in_memory = shm.is_dir() and os.access(shm, os.W_OK)
    root = (
        Path(tempfile.mkdtemp(prefix="moedrive-official-", dir=shm))
        if in_memory
        else tmp_path_factory.mktemp("official")
    )
    names = official_like_clip_names()
    write_dataset(
        root, names, link=True, n_frames=27, image_size=(8, 8), image_frames=[0], teacher_frames=[0]
    )
    yield root
    if in_memory:
        shutil.rmtree(root, ignore_errors=True)


@pytest.fixture
def make_clip(tmp_path: Path):
    """``make_clip(name, **write_clip_kwargs)`` writes a tiny clip under ``tmp_path / "root"``."""
    root = tmp_path / "root"

    def make(name: str, **kwargs: object) -> Path:
        kwargs.setdefault("image_size", TINY)
        kwargs.setdefault("n_frames", 30)
        return write_clip(root, name, **kwargs)

    make.root = root  # type: ignore[attr-defined]
    return make

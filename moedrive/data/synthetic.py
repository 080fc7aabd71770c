"""A procedural, seeded driving dataset whose images reveal the scenario and whose waypoints depend on it.

Each sample belongs to one of the five GEMINUS subsets. Its image is a small top-down-like picture: a grey road
with noise plus a coloured cue whose colour and place identify the subset (the paper's Fig. 6 expert colours).
Its future waypoints follow a subset-specific manoeuvre at the sampled speed: merging drifts left, overtaking
swerves out and back, emergency braking decelerates hard, give-way creeps forward, traffic-sign stops at a line.
So routing is learnable from the image, and an expert that knows the subset predicts better than one that
averages. A small ``ambiguous_fraction`` has no cue (the Global Expert's case); ``overlap_fraction`` of merging
and emergency-brake samples also carry the traffic-sign cue and label (as Bench2Drive's overlapping subsets do).

Everything is generated in memory from ``seed`` and the split, so two runs see identical data.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from moedrive.registry import register_dataset
from moedrive.subsets import (
    EMERGENCY_BRAKE,
    EXPERT_COLOURS,
    GIVE_WAY,
    MERGING,
    OVERTAKING,
    SUBSETS,
    TRAFFIC_SIGN,
    single_label,
)
from moedrive.types import NUM_COMMANDS, NUM_WAYPOINTS, WAYPOINT_DT

CUE_COLOURS = {
    subset: EXPERT_COLOURS[name] for subset, name in enumerate(SUBSETS)
}  # the paper's expert colours
# Cue boxes as fractions of the image (top, bottom, left, right); the ego drives to the right from the left edge.
CUE_BOXES = {
    MERGING: (0.05, 0.25, 0.30, 0.70),
    OVERTAKING: (0.40, 0.60, 0.55, 0.70),
    EMERGENCY_BRAKE: (0.40, 0.60, 0.25, 0.35),
    GIVE_WAY: (0.75, 0.95, 0.45, 0.60),
    TRAFFIC_SIGN: (0.05, 0.20, 0.85, 0.95),
}
_SPLIT_IDS = {"train": 0, "val": 1, "test": 2}
LABEL_RULES = ("last", "first", "duplicate")
MAX_NOISE = 255.0
"""Largest per-pixel noise std (0-255 scale): beyond it the images are noise."""
"""``duplicate``: a train sample with two subsets appears once per label; val/test use ``last``."""


@dataclass
class SyntheticConfig:
    num_samples: dict[str, int] = field(default_factory=lambda: {"train": 2000, "val": 400, "test": 400})
    image_size: list[int] = field(default_factory=lambda: [32, 64])
    """(H, W) of the generated images."""
    seed: int = 0
    ambiguous_fraction: float = 0.05
    overlap_fraction: float = 0.1
    label_rule: str = "last"
    noise: float = 12.0
    """Std of the per-pixel noise (0-255 scale)."""
    teacher: bool = False
    """Also emit teacher feature/value targets (a fixed random projection of the waypoints) to exercise distillation."""
    augment: bool = False
    """Augment ``train`` images as Bench2DriveZoo's TCP does (:mod:`moedrive.data.augment`)."""

    @classmethod
    def from_dict(cls, options: Mapping[str, Any]) -> SyntheticConfig:
        """The config from the ``data.dataset`` node's options (without ``name``); unknown keys are an error."""
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(options) - known)
        if unknown:
            raise ValueError(f"synthetic data has no option(s) {unknown}; its options are {sorted(known)}")
        return cls(**options)

    @staticmethod
    def check_node(node: Mapping[str, Any], name: str) -> None:
        """The command line's check of the composed node: every split's sample count a positive integer."""
        counts = node.get("num_samples")
        if isinstance(counts, Mapping):
            for split, value in counts.items():
                if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                    raise ValueError(
                        f"data.dataset.num_samples.{split}={value!r}: must be a positive integer"
                    )

    def validate(self) -> None:
        """One-line errors naming the key (as ``data.dataset.<key>``) for values that cannot give data."""
        key = "data.dataset"
        if not isinstance(self.num_samples, Mapping):
            raise ValueError(f"{key}.num_samples={self.num_samples!r}: must map split -> count")
        for split, n in self.num_samples.items():
            if isinstance(n, bool) or not isinstance(n, int):
                raise ValueError(f"{key}.num_samples.{split}={n!r}: must be an integer > 0")
            if n <= 0:
                raise ValueError(f"{key}.num_samples.{split}={n}: must be > 0")
        size = list(self.image_size) if isinstance(self.image_size, Sequence) else [self.image_size]
        if len(size) != 2 or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size):
            raise ValueError(f"{key}.image_size={self.image_size!r}: must be [H, W] integers > 0")
        for name in ("ambiguous_fraction", "overlap_fraction"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not 0.0 <= value <= 1.0:
                raise ValueError(f"{key}.{name}={value!r}: must be in [0, 1]")
        noise_ok = isinstance(self.noise, (int, float)) and not isinstance(self.noise, bool)
        if not noise_ok or not math.isfinite(self.noise) or not 0.0 <= self.noise <= MAX_NOISE:
            # NaN would pass a `< 0` test and turn every image into zeros (NaN cast to uint8)
            raise ValueError(f"{key}.noise={self.noise!r}: must be a finite number in [0, {MAX_NOISE:g}]")
        if self.label_rule not in LABEL_RULES:
            raise ValueError(f"{key}.label_rule={self.label_rule!r}: must be one of {', '.join(LABEL_RULES)}")
        if not isinstance(self.augment, bool):
            raise ValueError(f"{key}.augment={self.augment!r}: must be true or false")


def manoeuvre(subset: int, speed: float, times: np.ndarray) -> np.ndarray:
    """Cumulative (forward, right) waypoints of a subset's manoeuvre at ``speed`` m/s for the given times."""
    forward = speed * times
    right = np.zeros_like(times)
    if subset == MERGING:
        right = -3.5 * np.clip(times / 2.0, 0, 1) ** 2
    elif subset == OVERTAKING:
        right = -3.0 * np.sin(np.pi * times / 2.5)
    elif subset == EMERGENCY_BRAKE:
        decel = 6.0
        t_stop = speed / decel
        t = np.minimum(times, t_stop)
        forward = speed * t - 0.5 * decel * t**2
    elif subset == GIVE_WAY:
        forward = 0.3 * speed * times
        right = 0.4 * times**2
    elif subset == TRAFFIC_SIGN:
        forward = np.minimum(speed * times, 3.0)
    return np.stack([forward, right], axis=-1).astype(np.float32)


@register_dataset("synthetic", config=SyntheticConfig)
class SyntheticDrivingDataset(Dataset):
    """In-memory synthetic samples following moedrive's batch contract (see :mod:`moedrive.types`)."""

    def __init__(self, config: SyntheticConfig, split: str) -> None:
        if split not in _SPLIT_IDS:
            raise ValueError(f"unknown split {split!r}; use one of {sorted(_SPLIT_IDS)}")
        if split not in config.num_samples:
            raise ValueError(f"synthetic data: num_samples has no entry for split {split!r}")
        config.validate()
        self.config = config
        self.split = split
        n = int(config.num_samples[split])
        height, width = (int(v) for v in config.image_size)
        rng = np.random.default_rng([config.seed, _SPLIT_IDS[split]])
        times = WAYPOINT_DT * np.arange(1, NUM_WAYPOINTS + 1)

        subsets = rng.integers(0, len(SUBSETS), n)
        ambiguous = rng.random(n) < config.ambiguous_fraction
        overlap = (rng.random(n) < config.overlap_fraction) & np.isin(subsets, (MERGING, EMERGENCY_BRAKE))
        speed = rng.uniform(2.0, 10.0, n).astype(np.float32)

        images = np.full((n, height, width, 3), 110, dtype=np.float32)
        images[:, int(0.3 * height) : int(0.7 * height)] = 70  # the road
        images += rng.normal(0.0, config.noise, images.shape)
        for i in range(n):
            if ambiguous[i]:
                continue
            cues = [int(subsets[i])] + ([TRAFFIC_SIGN] if overlap[i] else [])
            for cue in cues:
                top, bottom, left, right = CUE_BOXES[cue]
                images[
                    i, int(top * height) : int(bottom * height), int(left * width) : int(right * width)
                ] = CUE_COLOURS[cue]
        self.image = (
            torch.from_numpy(np.clip(images, 0, 255).astype(np.uint8)).permute(0, 3, 1, 2).contiguous()
        )
        self.speed = torch.from_numpy(speed)
        self.waypoints = torch.from_numpy(
            np.stack([manoeuvre(int(s), float(v), times) for s, v in zip(subsets, speed)])
        )
        self.target_point = torch.from_numpy(
            np.stack([rng.uniform(15.0, 30.0, n), rng.uniform(-2.0, 2.0, n)], axis=1).astype(np.float32)
        )
        self.command = torch.nn.functional.one_hot(
            torch.from_numpy(rng.integers(0, NUM_COMMANDS, n)), NUM_COMMANDS
        ).float()
        multi = np.zeros((n, len(SUBSETS)), dtype=bool)
        multi[np.arange(n), subsets] = True
        multi[overlap, TRAFFIC_SIGN] = True
        self.scenario_multi = torch.from_numpy(multi)
        rule = "last" if config.label_rule == "duplicate" else config.label_rule
        self.scenario = torch.tensor([single_label(np.flatnonzero(row), rule) for row in multi])
        # entry k -> (sample, router target): ``duplicate`` repeats a two-label train sample once per label
        self._entry = torch.arange(n)
        self._entry_label = self.scenario.clone()
        if config.label_rule == "duplicate" and split == "train":
            sample, subset = np.nonzero(multi)  # row-major: a sample's labels next to each other
            self._entry = torch.from_numpy(sample)
            self._entry_label = torch.from_numpy(subset.astype(np.int64))
        self._augmenter = None
        if config.augment and split == "train":
            from moedrive.data.augment import TcpAugment

            self._augmenter = TcpAugment()
        self.ambiguous = torch.from_numpy(ambiguous)
        self.teacher = None
        if config.teacher:
            projection = np.random.default_rng(config.seed + 1000).normal(size=(NUM_WAYPOINTS * 2, 1537))
            teacher = np.tanh(self.waypoints.reshape(n, -1).numpy() @ projection / 8.0).astype(np.float32)
            self.teacher = torch.from_numpy(teacher)

    def __len__(self) -> int:
        return len(self._entry)

    def __getitem__(self, k: int) -> dict[str, torch.Tensor]:
        i = int(self._entry[k])
        image = self.image[i] if self._augmenter is None else self._augmenter(self.image[i])
        sample = {
            "image": image,
            "speed": self.speed[i],
            "target_point": self.target_point[i],
            "command": self.command[i],
            "waypoints": self.waypoints[i],
            "scenario": self._entry_label[k],
            "scenario_multi": self.scenario_multi[i],
        }
        if self.teacher is not None:
            sample["teacher_feature"] = self.teacher[i, :1536].clamp_min(0)
            sample["teacher_value"] = self.teacher[i, 1536:]
        return sample

"""``Bench2DriveDataset``: samples of the stored index as the batch contract of :mod:`moedrive.types`.

Everything numeric comes from the index arrays (no annotation is read at training time); the only per-sample
I/O is the camera frame, read from the frame cache when one was built, else decoded from its JPEG at reduced
scale.
"""

from __future__ import annotations

import difflib
import logging
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from moedrive.data import SPLITS  # ``test`` is the validation clips again: the paper's open-loop evaluation
from moedrive.data.bench2drive.cache import FrameCache
from moedrive.data.bench2drive.camera import camera_folders, chw_array, open_camera_frames
from moedrive.data.bench2drive.clips import resolve_val_clips, split_of
from moedrive.data.bench2drive.errors import ConfigError, EmptySplitError, IndexFormatError, StaleFileError
from moedrive.data.bench2drive.index import ensure_index
from moedrive.data.bench2drive.layout import CAMERA_DIR
from moedrive.data.bench2drive.samples import NAN_HEADING_MODES
from moedrive.data.bench2drive.stored import ScanOptions, load_index
from moedrive.data.slots import batch_array
from moedrive.registry import register_dataset
from moedrive.subsets import SCENARIO_TABLES, SUBSETS, single_label
from moedrive.types import (
    COMMAND,
    IMAGE,
    NUM_COMMANDS,
    SCENARIO,
    SCENARIO_MULTI,
    SPEED,
    TARGET_POINT,
    TEACHER_FEATURE,
    TEACHER_VALUE,
    WAYPOINTS,
)

log = logging.getLogger(__name__)

LABEL_RULES = ("duplicate", "last", "first")


@dataclass
class Bench2DriveConfig:
    """Options of :func:`build_bench2drive_dataset` (the ``data.dataset`` node minus ``name``)."""

    root: str | None = None
    """Folder of clip folders (required)."""
    index_dir: str | None = None
    """Where the index (and frame cache, summary) lives; default ``root``."""
    camera: str = "rgb_front"
    """A ``camera/`` folder, or ``tcp_three``: left, front and right stitched as Bench2DriveZoo's TCP does."""
    image_size: Sequence[int] = (256, 900)
    """``(H, W)`` of ``image`` (TCP/GEMINUS: 256x900)."""
    crop: Sequence[int] | None = None
    """Optional ``(top, bottom, left, right)`` pixel box applied before the resize (see ``camera.py``)."""
    teacher: bool = True
    """Emit ``teacher_feature``/``teacher_value``; clips without ``expert_assessment`` are then skipped."""
    scenario_table: str = "bench2drive"
    """``bench2drive`` or ``embedded`` (moedrive's simulator clips)."""
    label_rule: str = "duplicate"
    """Router target of a frame of a clip in two subsets. ``duplicate`` (the authors' release): in ``train``
    one sample per (frame, label), so the frame trains both experts and the router sees both targets; in
    ``val``/``test`` each frame once, labelled by ``last``. ``last``/``first``: one sample per frame, with
    the highest/lowest subset id (see :func:`moedrive.subsets.single_label`)."""
    nan_heading: str = "zero"
    """``zero``: a NaN heading is 0, as TCP's loader (counted in the summary); ``skip``: skip the clip."""
    augment: bool = False
    """Augment ``train`` images as Bench2DriveZoo's TCP does (:mod:`moedrive.data.augment`); never
    val/test."""
    cache: bool = True
    """Use the resized-frame cache when ``moedrive data index --cache`` built one for this size and crop."""
    cache_dir: str | None = None
    """Base folder of the frame cache (``--cache-dir``; default ``$XDG_CACHE_HOME/moedrive``, see ``cache.py``)."""
    max_samples: int | None = None
    """Keep at most this many samples, evenly spread over the split (quick runs)."""
    subsets: Sequence[str] | None = None
    """Only the clips of these GEMINUS subsets (names, e.g. ``[merging]``), in every split (a SingleExpert trained
    on one subset, the study's ``--subset-controls``); ``None``: every clip."""
    val_clips: str | Sequence[str] | None = None
    """Validation clips: a list file, a list of names, or ``None`` for the 50 official clips."""
    index_workers: int | None = None
    """Scan processes if the index must be built here (default: up to 8)."""

    @classmethod
    def from_dict(cls, cfg: Mapping[str, Any]) -> Bench2DriveConfig:
        known = [f.name for f in fields(cls)]
        unknown = [k for k in cfg if k not in known]
        if unknown:
            hints = [
                f"{k!r} (did you mean {m[0]!r}?)"
                if (m := difflib.get_close_matches(k, known, 1))
                else repr(k)
                for k in unknown
            ]
            raise ConfigError(
                f"unknown bench2drive dataset option(s) {', '.join(hints)}; known: {', '.join(known)}"
            )
        config = cls(
            **{
                k: (list(v) if isinstance(v, Sequence) and not isinstance(v, str) else v)
                for k, v in cfg.items()
            }
        )
        config.validate()
        return config

    @staticmethod
    def check_node(node: Mapping[str, Any], name: str) -> None:
        """The command line's checks of the composed ``data.dataset`` node (a missing value reads ``"???"``):
        ``root`` set and a folder, ``max_samples`` a positive integer or null."""
        root = node.get("root")
        if str(root) in ("???", "", "None"):
            raise ValueError(
                f"data.dataset.root is not set: pass data.dataset.root=/path/to/Bench2Drive-base "
                f"(or set BENCH2DRIVE_ROOT) for data={name}"
            )
        if not Path(str(root)).expanduser().is_dir():
            raise ValueError(f"data.dataset.root={root}: no such folder")
        cap = node.get("max_samples")
        if cap is not None and (isinstance(cap, bool) or not isinstance(cap, int) or cap <= 0):
            raise ValueError(f"data.dataset.max_samples={cap!r}: must be a positive integer")

    def validate(self) -> None:
        if not self.root:
            raise ConfigError("bench2drive dataset needs 'root': the folder of Bench2Drive clip folders")
        if not Path(self.root).expanduser().is_dir():
            raise ConfigError(f"bench2drive root {self.root!r} does not exist or is not a folder")
        size = list(self.image_size)
        if len(size) != 2 or not all(isinstance(v, int) and v > 0 for v in size):
            raise ConfigError(f"data.dataset.image_size={self.image_size!r}: must be [H, W] integers > 0")
        if self.crop is not None and (len(self.crop) != 4 or not all(isinstance(v, int) for v in self.crop)):
            raise ConfigError(
                f"data.dataset.crop={self.crop!r}: must be [top, bottom, left, right] integers or null"
            )
        if self.scenario_table not in SCENARIO_TABLES:
            raise ConfigError(
                f"scenario_table {self.scenario_table!r} unknown; known: {sorted(SCENARIO_TABLES)}"
            )
        if self.label_rule not in LABEL_RULES:
            raise ConfigError(
                f"data.dataset.label_rule={self.label_rule!r}: must be one of {', '.join(LABEL_RULES)}"
            )
        if not isinstance(self.augment, bool):
            raise ConfigError(f"data.dataset.augment={self.augment!r}: must be true or false")
        if self.nan_heading not in NAN_HEADING_MODES:
            raise ConfigError(
                f"data.dataset.nan_heading={self.nan_heading!r}: "
                f"must be one of {', '.join(NAN_HEADING_MODES)}"
            )
        if self.max_samples is not None and (
            isinstance(self.max_samples, bool)
            or not isinstance(self.max_samples, int)
            or self.max_samples < 1
        ):
            raise ConfigError(f"data.dataset.max_samples={self.max_samples!r}: must be > 0 (or null: no cap)")
        if self.subsets is not None:
            bad = [x for x in self.subsets if x not in SUBSETS]
            if bad or not self.subsets or isinstance(self.subsets, str):
                raise ConfigError(
                    f"data.dataset.subsets={self.subsets!r}: a list of subset names ({', '.join(SUBSETS)}) or null"
                )

    @property
    def scan_options(self) -> ScanOptions:
        """What the index must have checked (the camera, teacher, table and NaN-heading options)."""
        return ScanOptions(self.camera, bool(self.teacher), self.scenario_table, self.nan_heading)


@register_dataset("bench2drive", config=Bench2DriveConfig)
class Bench2DriveDataset(Dataset):
    """One split of an indexed Bench2Drive tree; ``dataset[k]`` is a sample dict per :mod:`moedrive.types`.

    Args:
        config: the options (see :class:`Bench2DriveConfig`).
        split: ``train`` (every clip not in the validation list), ``val`` or ``test`` (the validation clips).
    """

    def __init__(self, config: Bench2DriveConfig, split: str) -> None:
        if split not in SPLITS:
            raise ConfigError(f"unknown split {split!r}; use one of {SPLITS}")
        config.validate()
        self.config, self.split = config, split
        self.root = Path(config.root).expanduser().resolve()
        self.image_size = (int(config.image_size[0]), int(config.image_size[1]))
        self.crop = None if config.crop is None else tuple(int(v) for v in config.crop)
        index = ensure_index(
            self.root,
            config.index_dir,
            config.scan_options,
            workers=config.index_workers,
            val_clips=config.val_clips,
        )
        val_names, val_source = resolve_val_clips(config.val_clips)
        wanted = "train" if split == "train" else "val"
        in_split = np.array([split_of(c.name, val_names) == wanted for c in index.clips], dtype=bool)
        if config.subsets is not None:  # only the clips of these subsets
            ids = {SUBSETS.index(x) for x in config.subsets}
            in_split &= np.array([bool(ids & set(c.subsets)) for c in index.clips], dtype=bool)
        clip_of = index.arrays["clip"]
        rows = np.flatnonzero(in_split[clip_of]) if len(index.clips) else np.zeros(0, np.int64)
        if rows.size == 0:
            raise EmptySplitError(
                f"split {split!r} of {self.root} has no samples ({int(in_split.sum())} of "
                f"{len(index.clips)} indexed clips are in it; validation list: {val_source}"
                f"{'' if config.subsets is None else f'; subsets {list(config.subsets)}'}); "
                f"see {index.index_dir / 'index_summary.json'}"
            )
        subsets = [c.subsets for c in index.clips]
        if config.label_rule == "duplicate" and wanted == "train":
            rows, labels = _one_row_per_label(rows, clip_of, subsets)
        else:
            rule = "last" if config.label_rule == "duplicate" else config.label_rule
            labels = np.array([single_label(s, rule) for s in subsets], dtype=np.int64)[clip_of[rows]]
        if config.max_samples is not None and config.max_samples < rows.size:
            keep = (np.arange(config.max_samples) * rows.size) // config.max_samples
            rows, labels = rows[keep], labels[keep]
        if wanted == "val":
            found = len(val_names & {c.name for c in index.clips})
            log.info(
                "%s split: %d of %d listed validation clips indexed (%s)",
                split,
                found,
                len(val_names),
                val_source,
            )

        arrays = index.arrays
        self._rows = rows
        self._clip = clip_of[rows]
        self._frame = arrays["frame"][rows]
        starts = np.array([c.start for c in index.clips], dtype=np.int64)
        self._cache_row = rows - starts[self._clip]
        self._speed = arrays["speed"][rows].astype(np.float32)
        self._target = arrays["target_point"][rows].astype(np.float32)
        self._command = np.eye(NUM_COMMANDS, dtype=np.float32)[arrays["command"][rows]]
        self._waypoints = arrays["waypoints"][rows].astype(np.float32)
        multi = np.zeros((len(index.clips), len(SUBSETS)), dtype=bool)
        for k, clip in enumerate(index.clips):
            multi[k, list(clip.subsets)] = True
        self.scenario_labels = labels
        """Router target of every sample (e.g. for a class-balanced sampler)."""
        self._scenario_multi = multi[self._clip]
        self.teacher = bool(config.teacher)
        if self.teacher:
            self._teacher_value = arrays["teacher_value"][rows].astype(np.float32)
        # opened now: a later rebuild of the index (other options, same folder) replaces the file, not the map
        self._teacher_feature: np.ndarray | None = arrays["teacher_feature"] if self.teacher else None
        self._index_dir, self._build_id = index.index_dir, index.build_id
        self.clip_names = [c.name for c in index.clips]
        folders = camera_folders(config.camera)
        self._image_dirs = [
            tuple(os.path.join(self.root, c.name, CAMERA_DIR, f) for f in folders) for c in index.clips
        ]
        self._image_stats = arrays["image_stats"][rows]  # [n, cameras, (size, mtime_ns)] at index time
        self.augment = bool(config.augment) and split == "train"
        self._augmenter = None
        self._cache = (
            FrameCache.open(index, self.image_size, self.crop, cache_dir=config.cache_dir)
            if config.cache
            else None
        )
        log.info(
            "bench2drive %s: %d samples from %d clips (%s)",
            split,
            rows.size,
            int(np.unique(self._clip).size),
            "frame cache" if self._cache is not None else "JPEG decode",
        )

    def __len__(self) -> int:
        return int(self._rows.size)

    def image_paths(self, k: int) -> list[str]:
        """The camera JPEG(s) of sample ``k`` (``tcp_three``: left, front, right)."""
        name = f"{int(self._frame[k]):05d}.jpg"
        return [os.path.join(d, name) for d in self._image_dirs[self._clip[k]]]

    def image_path(self, k: int) -> str:
        """The camera JPEG of sample ``k`` (``tcp_three``: the front camera's)."""
        paths = self.image_paths(k)
        return paths[len(paths) // 2]

    def check_unchanged(self, k: int) -> list[str]:
        """The camera files of sample ``k``, after checking each still has the size and modification time
        the index recorded (an edit after indexing is not what the index checked).

        Raises:
            StaleFileError: naming the changed file and how to re-index.
        """
        paths = self.image_paths(k)
        for path, (size, mtime) in zip(paths, self._image_stats[k], strict=True):
            try:
                st = os.stat(path)
            except FileNotFoundError:
                raise StaleFileError(
                    f"{path}: deleted after the index was built; re-run `moedrive data index {self.root}`"
                ) from None
            if st.st_size != size or st.st_mtime_ns != mtime:
                raise StaleFileError(
                    f"{path}: changed after the index was built (size {int(size)} -> {st.st_size} bytes, "
                    f"mtime {int(mtime)} -> {st.st_mtime_ns} ns); its content was not checked: "
                    f"re-run `moedrive data index {self.root}`"
                )
        return paths

    def load_image(self, k: int, out: np.ndarray | None = None) -> np.ndarray:
        """``uint8 [3, H, W]`` model input of sample ``k`` (frame cache, else JPEG), written into ``out``."""
        if out is None:
            out = np.empty((3, *self.image_size), dtype=np.uint8)
        if self._cache is not None:
            return self._cache.read_into(int(self._clip[k]), int(self._cache_row[k]), out)
        return chw_array(open_camera_frames(self.check_unchanged(k), self.image_size, self.crop), out)

    def __getitem__(self, k: int) -> dict[str, torch.Tensor]:
        return self.__getitems__([k])[0]

    def __getitems__(self, indices: Sequence[int]) -> list[dict[str, torch.Tensor]]:
        """Several samples at once (``DataLoader`` calls this for a batch): the numeric fields are gathered
        with one array lookup each instead of one small tensor per field and sample."""
        ks = np.asarray(indices, dtype=np.int64).reshape(-1)
        n = self._rows.size
        if ks.size and (ks.min() < -n or ks.max() >= n):
            raise IndexError(f"sample index out of range for {n} samples: {list(indices)[:8]}")
        ks = np.where(ks < 0, ks + n, ks)
        # One buffer for the whole batch, in a loader worker a reusable shared segment that the collate sends as
        # it is (moedrive.data.slots): fresh buffers are page-faulted in for every batch (about 170 faults per
        # 256x900 frame, a quarter of its decode time from the cache).
        images = batch_array((ks.size, 3, *self.image_size), np.uint8)
        for row, k in enumerate(ks):
            self.load_image(int(k), images[row])
        image_tensors = torch.from_numpy(images).unbind(0)
        if self.augment:
            if self._augmenter is None:
                from moedrive.data.augment import TcpAugment  # torchvision only where augmentation is on

                self._augmenter = TcpAugment()
            image_tensors = tuple(self._augmenter(image) for image in image_tensors)
        columns = {
            IMAGE: image_tensors,
            SPEED: torch.from_numpy(self._speed[ks]).unbind(0),
            TARGET_POINT: torch.from_numpy(self._target[ks]).unbind(0),
            COMMAND: torch.from_numpy(self._command[ks]).unbind(0),
            WAYPOINTS: torch.from_numpy(self._waypoints[ks]).unbind(0),
            SCENARIO: torch.from_numpy(self.scenario_labels[ks]).unbind(0),
            SCENARIO_MULTI: torch.from_numpy(self._scenario_multi[ks]).unbind(0),
        }
        if self.teacher:
            if self._teacher_feature is None:
                self._teacher_feature = self._reopen_teacher_features()
            columns[TEACHER_FEATURE] = torch.from_numpy(self._teacher_feature[self._rows[ks]]).unbind(0)
            columns[TEACHER_VALUE] = torch.from_numpy(self._teacher_value[ks]).unbind(0)
        return [{key: values[i] for key, values in columns.items()} for i in range(ks.size)]

    def _reopen_teacher_features(self) -> np.ndarray:
        index = load_index(self._index_dir, verify=False)  # checked when this dataset was made
        if index.build_id != self._build_id:
            raise IndexFormatError(
                f"the index in {self._index_dir} was rebuilt (build {index.build_id}, "
                f"this dataset: {self._build_id}) "
                "after this dataset was created: recreate the dataset"
            )
        return index.arrays["teacher_feature"]

    def __getstate__(self) -> dict[str, Any]:  # a spawned loader worker reopens the memory map itself
        return {**self.__dict__, "_teacher_feature": None}


def _one_row_per_label(
    rows: np.ndarray, clip_of: np.ndarray, subsets: list[tuple[int, ...]]
) -> tuple[np.ndarray, np.ndarray]:
    """``label_rule: duplicate``: every index row once per subset of its clip, the entries of one frame next
    to each other (ascending subset id)."""
    width = max((len(s) for s in subsets), default=1)
    table = np.full((len(subsets), width), -1, dtype=np.int64)  # subset ids of each clip, -1 padded
    for k, ids in enumerate(subsets):
        table[k, : len(ids)] = sorted(ids)
    labels = table[clip_of[rows]]  # [n, width]
    keep = labels >= 0
    return np.repeat(rows, keep.sum(1)), labels[keep]


def build_bench2drive_dataset(cfg: Mapping[str, Any], split: str) -> Bench2DriveDataset:
    """The dataset of one split from a plain config dict (keys: :class:`Bench2DriveConfig`'s fields).

    Builds the index first (with a log line) when it is missing, stale or was built with other options.
    """
    return Bench2DriveDataset(Bench2DriveConfig.from_dict(cfg), split)

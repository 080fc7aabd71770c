"""The resized-frame cache: every sample frame already cropped and resized, so training skips JPEG decoding.

``moedrive data index ROOT --cache`` writes, during its scan, one ``uint8 [n_samples, 3, H, W]`` ``.npy`` per
clip (rows in the index's sample order) into ``bench2drive_cache/<camera>_<H>x<W>[_crop-T-B-L-R]/`` plus a
``meta.json`` that ties the variant to the index's ``build_id``. The dataset memory-maps a clip's file on
first use; a cache whose ``build_id``, size, crop or per-clip row counts do not match is ignored (with a
warning), never half-used.

Frames are stored planar (the batch layout), so a cached sample is one contiguous copy. Size: 256x900 RGB is
691 kB a sample, 0.7 GB per thousand samples.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from moedrive.data.bench2drive.clips import CACHE_DIRNAME
from moedrive.data.bench2drive.errors import IndexFormatError

if TYPE_CHECKING:
    from moedrive.data.bench2drive.index import StoredIndex

log = logging.getLogger(__name__)


def cache_directory(
    index_dir: str | os.PathLike[str], camera: str, image_size: Sequence[int], crop: Sequence[int] | None
) -> Path:
    """The folder of one cache variant."""
    name = f"{camera}_{int(image_size[0])}x{int(image_size[1])}"
    if crop is not None:
        name += "_crop-" + "-".join(str(int(v)) for v in crop)
    return Path(index_dir) / CACHE_DIRNAME / name


def _variant(image_size: Sequence[int], crop: Sequence[int] | None) -> dict[str, Any]:
    return {
        "image_size": [int(v) for v in image_size],
        "crop": None if crop is None else [int(v) for v in crop],
    }


def write_cache_meta(
    directory: Path, index: StoredIndex, image_size: Sequence[int], crop: Sequence[int] | None
) -> None:
    """Record which index build (and which clips) a freshly written cache variant belongs to."""
    meta = {
        "build_id": index.build_id,
        "camera": index.options.camera,
        **_variant(image_size, crop),
        "clips": {c.name: c.n_samples for c in index.clips},
    }
    tmp = directory / f".meta.json.{os.getpid()}.tmp"
    tmp.write_text(json.dumps(meta, indent=1), encoding="utf-8")
    os.replace(tmp, directory / "meta.json")


class FrameCache:
    """Read access to one cache variant; memory maps are opened lazily, per process."""

    def __init__(self, directory: Path, clip_names: list[str], shape: tuple[int, int]) -> None:
        self.directory = directory
        self.clip_names = clip_names
        self.shape = shape
        self._meta_stamp = os.stat(directory / "meta.json").st_mtime_ns
        self._maps: dict[int, np.ndarray] = {}

    @classmethod
    def open(
        cls, index: StoredIndex, image_size: Sequence[int], crop: Sequence[int] | None
    ) -> FrameCache | None:
        """The matching, complete cache variant of ``index``, or ``None`` (with the reason logged)."""
        directory = cache_directory(index.index_dir, index.options.camera, image_size, crop)
        meta_path = directory / "meta.json"
        if not meta_path.is_file():
            log.warning(
                "no frame cache in %s: decoding JPEGs (build one with `moedrive data index --cache`)",
                directory,
            )
            return None
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
        want = {"build_id": index.build_id, "camera": index.options.camera, **_variant(image_size, crop)}
        if any(meta.get(k) != v for k, v in want.items()) or meta.get("clips") != {
            c.name: c.n_samples for c in index.clips
        }:
            log.warning(
                "frame cache in %s belongs to another index build: ignored, decoding JPEGs", directory
            )
            return None
        missing = [c.name for c in index.clips if not (directory / f"{c.name}.npy").is_file()]
        if missing:
            log.warning(
                "frame cache in %s lacks %d clip files (e.g. %s): ignored",
                directory,
                len(missing),
                missing[0],
            )
            return None
        return cls(directory, [c.name for c in index.clips], (int(image_size[0]), int(image_size[1])))

    def frame(self, clip: int, row: int) -> np.ndarray:
        """``uint8 [3, H, W]`` of the clip's ``row``-th sample (a view into the memory map)."""
        frames = self._maps.get(clip)
        if frames is None:
            if os.stat(self.directory / "meta.json").st_mtime_ns != self._meta_stamp:
                raise IndexFormatError(
                    f"frame cache {self.directory} was rewritten while in use: recreate the dataset"
                )
            frames = np.load(
                self.directory / f"{self.clip_names[clip]}.npy", mmap_mode="r", allow_pickle=False
            )
            if frames.shape[1:] != (3, *self.shape):
                raise IndexFormatError(
                    f"{self.directory}: {self.clip_names[clip]}.npy has frames {frames.shape[1:]}"
                )
            self._maps[clip] = frames
        return frames[row]

    def __getstate__(self) -> dict[str, Any]:  # loader workers reopen their own maps
        return {**self.__dict__, "_maps": {}}

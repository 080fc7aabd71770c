"""Bench2Drive clips as published: index (scan once, safe format), dataset, shared camera preprocessing.

Modules by role: ``clips`` (names, split, fingerprint), ``samples`` (GEMINUS' sample rules and ego transform),
``layout`` (the clip format and its completion marker), ``stored`` (the index's types and its reader), ``scan``
(per-clip checks), ``index`` (build/rebuild), ``summary`` (counts), ``cache`` (resized frames),
``camera`` (the preprocessing shared with closed-loop agents), ``dataset``, ``cache_report`` (the frame cache's
read speed), ``generator`` (tiny synthetic clips and defects for tests).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

# Exports resolve on first use (PEP 562): importing a submodule such as ``clips`` or ``index`` (what
# `moedrive data index` needs) must not import ``dataset`` and with it torch.
_EXPORTS = {
    "load_camera_jpeg": "camera",
    "prepare_camera": "camera",
    "to_chw_tensor": "camera",
    "official_val_clips": "clips",
    "Bench2DriveConfig": "dataset",
    "Bench2DriveDataset": "dataset",
    "build_bench2drive_dataset": "dataset",
    "ClipError": "errors",
    "ConfigError": "errors",
    "EmptySplitError": "errors",
    "build_index": "index",
    "ensure_index": "index",
    "ScanOptions": "stored",
    "StoredIndex": "stored",
    "load_index": "stored",
}

if TYPE_CHECKING:
    from moedrive.data.bench2drive.camera import load_camera_jpeg, prepare_camera, to_chw_tensor
    from moedrive.data.bench2drive.clips import official_val_clips
    from moedrive.data.bench2drive.dataset import (
        Bench2DriveConfig,
        Bench2DriveDataset,
        build_bench2drive_dataset,
    )
    from moedrive.data.bench2drive.errors import ClipError, ConfigError, EmptySplitError
    from moedrive.data.bench2drive.index import build_index, ensure_index
    from moedrive.data.bench2drive.stored import ScanOptions, StoredIndex, load_index


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


__all__ = [
    "Bench2DriveConfig",
    "Bench2DriveDataset",
    "ClipError",
    "ConfigError",
    "EmptySplitError",
    "ScanOptions",
    "StoredIndex",
    "build_bench2drive_dataset",
    "build_index",
    "ensure_index",
    "load_camera_jpeg",
    "load_index",
    "official_val_clips",
    "prepare_camera",
    "to_chw_tensor",
]

"""Clip folders on disk: their names, the train/val split, and a cheap fingerprint of the tree.

A clip folder is named ``<ScenarioType>_Town<XX>_Route<id>_Weather<id>`` (e.g.
``Accident_Town03_Route101_Weather23``; the layout inside it is :mod:`moedrive.data.bench2drive.layout`). The split is by name: the validation split is a list of clip names
(by default the 50 official Bench2Drive-base validation clips shipped as
``moedrive/data/bench2drive_val_clips.txt``, the Bench2DriveZoo TCP list); the training split is every other
clip.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable
from importlib import resources
from pathlib import Path

from moedrive.data.bench2drive.camera import camera_folders
from moedrive.data.bench2drive.errors import ConfigError, UnknownScenarioTypeError
from moedrive.data.bench2drive.layout import ANNO_DIR, CAMERA_DIR, CLIP_NAME, TEACHER_DIR
from moedrive.subsets import UnknownScenarioError, scenario_type_of_clip, subsets_of

INDEX_DIRNAME = "bench2drive_index"
CACHE_DIRNAME = "bench2drive_cache"
SUMMARY_FILENAME = "index_summary.json"
_OWN_PREFIXES = (INDEX_DIRNAME, CACHE_DIRNAME)  # our own folders, when the index lives inside the data root
OFFICIAL_VAL_LIST = "bench2drive_val_clips.txt"
CLIP_SPLITS = ("train", "val")
"""The splits a clip falls into (:func:`split_of`); a dataset's ``test`` split is the validation clips again."""


def clip_subsets(name: str, table: str = "bench2drive") -> tuple[str, tuple[int, ...]]:
    """The scenario type of a clip folder and the subset ids it belongs to.

    Raises:
        UnknownScenarioTypeError: badly named folder, or a type that is not in ``table``.
    """
    if not CLIP_NAME.match(name):
        raise UnknownScenarioTypeError(
            name, "folder is not named <ScenarioType>_Town<XX>_Route<id>_Weather<id>", value=name
        )
    try:
        scenario_type = scenario_type_of_clip(name)
        return scenario_type, subsets_of(scenario_type, table)
    except UnknownScenarioError as exc:
        raise UnknownScenarioTypeError(
            name,
            f"scenario type is not in the {table!r} subset table",
            key="scenario type",
            value=name.split("_Town")[0],
        ) from exc


def official_val_clips() -> list[str]:
    """The 50 official Bench2Drive-base validation clips (shipped with the package)."""
    text = resources.files("moedrive.data").joinpath(OFFICIAL_VAL_LIST).read_text(encoding="utf-8")
    return _parse_list(text)


def _parse_list(text: str) -> list[str]:
    names = [line.split("#", 1)[0].strip() for line in text.splitlines()]
    return [n for n in names if n]


def resolve_val_clips(val_clips: str | os.PathLike[str] | Iterable[str] | None) -> tuple[frozenset[str], str]:
    """The validation clip names and a description of where they came from.

    Args:
        val_clips: ``None`` for the official list; a path to a text file with one clip name a line (``#``
            starts a comment); or an explicit list of names.
    """
    if val_clips is None:
        return frozenset(official_val_clips()), "official"
    if isinstance(val_clips, (str, os.PathLike)):
        path = Path(val_clips)
        if not path.is_file():
            raise ConfigError(f"val_clips: {str(path)!r} is not a file (one clip name a line)")
        names = _parse_list(path.read_text(encoding="utf-8"))
        source = str(path)
    else:
        names = [str(n) for n in val_clips]
        source = "explicit list"
    bad = [n for n in names if not CLIP_NAME.match(n)]
    if bad:
        raise ConfigError(f"val_clips ({source}): not clip folder names: {bad[:5]}")
    return frozenset(names), source


def split_of(name: str, val_names: frozenset[str]) -> str:
    """``"val"`` for a listed validation clip, else ``"train"``."""
    return "val" if name in val_names else "train"


def list_clip_dirs(root: Path) -> list[str]:
    """Names of the candidate clip folders in ``root``, sorted (hidden and the index's own left out)."""
    names = []
    with os.scandir(root) as entries:
        for entry in entries:
            if entry.name.startswith(".") or entry.name.startswith(_OWN_PREFIXES):
                continue
            try:
                is_dir = entry.is_dir()
            except OSError:  # a symlink loop, a name too long: the scan names it as a malformed clip
                is_dir = True
            if is_dir:
                names.append(entry.name)
    return sorted(names)


def _mtime(path: Path) -> int:
    try:
        return os.stat(path).st_mtime_ns
    except FileNotFoundError:
        return -1
    except OSError:  # a symlink loop, a path that is a file: the scan names the clip and skips it
        return -2


def tree_fingerprint(root: Path, clip_names: list[str], camera: str) -> str:
    """A hash of the clip folders and the modification times of the folders the index reads.

    Adding, removing or renaming a clip or a frame file changes it; editing a file in place does not (a
    directory's mtime changes only when its entries do), which is why ``moedrive data index`` always rescans.
    """
    stamp = []
    for name in clip_names:
        clip = root / name
        stamp.append(
            [
                name,
                _mtime(clip),
                _mtime(clip / ANNO_DIR),
                *(_mtime(clip / CAMERA_DIR / folder) for folder in camera_folders(camera)),
                _mtime(clip / TEACHER_DIR),
            ]
        )
    return hashlib.sha256(json.dumps(stamp).encode()).hexdigest()

"""The stored index as it lies on disk, and reading it back: scan options, clip records, ``load_index``.

The types that building (:mod:`~moedrive.data.bench2drive.index`), scanning
(:mod:`~moedrive.data.bench2drive.scan`), the frame cache (:mod:`~moedrive.data.bench2drive.cache`) and the
summary (:mod:`~moedrive.data.bench2drive.summary`) share live here, below all of them, so their imports run
one way. The layout of ``bench2drive_index/`` is described in :mod:`moedrive.data.bench2drive.index`.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from moedrive.data.bench2drive.archives import sha256_of
from moedrive.data.bench2drive.clips import INDEX_DIRNAME, list_clip_dirs, tree_fingerprint
from moedrive.data.bench2drive.errors import IndexFormatError, IndexIntegrityError


@dataclass(frozen=True)
class ScanOptions:
    """What a scan checks; part of the index's identity (an index built with other options is rebuilt)."""

    camera: str = "rgb_front"
    teacher: bool = True
    scenario_table: str = "bench2drive"
    nan_heading: str = "zero"


INDEX_VERSION = 3  # 2: image_stats (size and mtime of every camera file a sample reads); 3: content hashes
SAMPLE_ARRAYS = ("clip", "frame", "speed", "target_point", "command", "waypoints", "image_stats")
TEACHER_ARRAYS = ("teacher_feature", "teacher_value")
_MEMMAPPED = ("teacher_feature",)  # large: shared through the page cache instead of copied into each worker


@dataclass(frozen=True)
class ClipRecord:
    """One indexed clip; its samples are rows ``start .. start + n_samples`` of the index arrays."""

    name: str
    scenario_type: str
    subsets: tuple[int, ...]
    start: int
    n_samples: int
    n_annotations: int


class StoredIndex:
    """A loaded index: clip records, per-sample arrays and the metadata they were built with."""

    def __init__(self, directory: Path, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
        self.directory = directory
        self.meta = meta
        self.arrays = arrays
        self.options = ScanOptions(**meta["options"])
        self.clips = [
            ClipRecord(
                c["name"], c["type"], tuple(c["subsets"]), c["start"], c["n_samples"], c["n_annotations"]
            )
            for c in meta["clips"]
        ]

    @property
    def index_dir(self) -> Path:
        """The folder holding ``bench2drive_index/`` (and the cache and summary)."""
        return self.directory.parent

    @property
    def build_id(self) -> str:
        return self.meta["build_id"]

    @property
    def n_samples(self) -> int:
        return int(self.meta["n_samples"])

    def staleness(self, root: Path, options: ScanOptions) -> str | None:
        """Why this index cannot serve ``root`` with ``options`` (``None`` when it can)."""
        if self.meta.get("version") != INDEX_VERSION:
            return f"index format version {self.meta.get('version')} != {INDEX_VERSION}"
        if self.options != options:
            diff = {
                k: (v, getattr(options, k))
                for k, v in asdict(self.options).items()
                if getattr(options, k) != v
            }
            return "built with other options " + ", ".join(
                f"{k}: {a!r} -> {b!r}" for k, (a, b) in diff.items()
            )
        if self.meta["fingerprint"] != tree_fingerprint(root, list_clip_dirs(root), options.camera):
            return "clip folders changed since it was built"
        return None


def meta_digest(meta: dict[str, Any], key: str = "meta_sha256") -> str:
    """sha256 of a meta.json's content without its own ``key`` (canonical JSON: sorted keys, no spaces)."""
    body = {k: v for k, v in meta.items() if k != key}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _mismatch(path: Path, actual: str, recorded: object, what: str) -> IndexIntegrityError:
    return IndexIntegrityError(
        f"{path} fails its content check (sha256 {actual[:16]}, recorded {str(recorded)[:16]}): {what} changed "
        "after it was written (a bad disk, an interrupted copy, an edit)"
    )


def _verify_index(directory: Path, meta: dict[str, Any], names: tuple[str, ...]) -> None:
    """Check meta.json's own hash and every array file's sha256 against what meta.json recorded."""
    if (actual := meta_digest(meta)) != meta.get("meta_sha256"):
        raise _mismatch(directory / "meta.json", actual, meta.get("meta_sha256"), "the index metadata")
    hashes = meta.get("hashes")
    if not isinstance(hashes, dict):
        raise IndexIntegrityError(f"{directory / 'meta.json'} records no content hashes")
    for name in names:
        path = directory / f"{name}.npy"
        if (actual := sha256_of(path)) != hashes.get(path.name):
            raise _mismatch(path, actual, hashes.get(path.name), "the index array")


def load_index(index_dir: str | os.PathLike[str], *, verify: bool = True) -> StoredIndex:
    """Load a stored index (no annotation is read).

    With ``verify`` (the default) meta.json and every array file are checked against the sha256 recorded when
    the index was written (an index of another format version is not: it is rebuilt anyway).

    Raises:
        IndexFormatError: no index there, or its files are unreadable or inconsistent.
        IndexIntegrityError: a file's bytes differ from what was written (an ``IndexFormatError``).
    """
    directory = Path(index_dir) / INDEX_DIRNAME
    meta_path = directory / "meta.json"
    if not meta_path.is_file():
        raise IndexFormatError(f"no index in {directory}")
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
        if not isinstance(meta, dict):
            raise ValueError(f"meta.json is a JSON {type(meta).__name__}, not an object")
        names = SAMPLE_ARRAYS + (TEACHER_ARRAYS if meta["options"]["teacher"] else ())
    except (OSError, ValueError, KeyError, TypeError, RecursionError) as exc:
        raise IndexFormatError(f"unreadable index in {directory}: {exc}") from exc
    try:
        if verify and meta.get("version") == INDEX_VERSION:
            _verify_index(directory, meta, names)
    except OSError as exc:
        raise IndexFormatError(f"unreadable index in {directory}: {exc}") from exc
    try:
        arrays = {
            name: np.load(
                directory / f"{name}.npy", allow_pickle=False, mmap_mode="r" if name in _MEMMAPPED else None
            )
            for name in names
        }
    except (OSError, ValueError, KeyError, TypeError, RecursionError) as exc:
        raise IndexFormatError(f"unreadable index in {directory}: {exc}") from exc
    n = meta.get("n_samples")
    wrong = {name: a.shape for name, a in arrays.items() if a.shape[:1] != (n,)}
    if wrong:
        raise IndexFormatError(f"index in {directory} is inconsistent: {n} samples but arrays {wrong}")
    return StoredIndex(directory, meta, arrays)

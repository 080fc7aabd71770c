"""The frame cache: every sample frame already cropped, resized and re-encoded compactly, outside the data root.

``moedrive data index ROOT --cache`` writes it during its scan (each scan worker streams its clip's frames one at a
time: decode the source JPEG, resize, encode, append), and training reads it instead of decoding the 1600x900
source JPEGs. Where it lives::

    <cache base>/frames/<root name>-<key>/<camera>_<H>x<W>[_crop-T-B-L-R]/
        meta.json                 which index build, size, crop, format; per-clip counts and bytes
        entries.npy               int64 [n_samples, 6]: clip, offset, length, crc32, source frame and its
                                  JPEG's bytes (index sample order)
        <clip>.frames             the clip's encoded frames, back to back
        <clip>.entries.npy        the clip's rows of entries.npy (written by its scan worker)

``<cache base>`` is ``--cache-dir`` (``data.dataset.cache_dir``), else ``$XDG_CACHE_HOME/moedrive``, else
``~/.cache/moedrive``: never the data root, which is often a read-only mount. ``<key>`` is a hash of the resolved
data root and index folder, so two trees (or two indexes of one tree) never share a cache; the format is recorded
in ``meta.json`` (rebuilding with another format replaces the variant instead of leaving a stale twin).

Formats (measured in docs/performance.md): ``jpeg`` (default; quality :data:`DEFAULT_QUALITY` at the training
size: about a fifth of the source JPEG's bytes for a 256x900 frame from a 1600x900 one, and decoding it costs a
fourteenth of decoding + resizing the source), ``raw`` (planar ``uint8``: no decode at all, but 691 kB a 256x900
sample, twice the source JPEG), ``png`` and ``webp`` (lossless: larger than the source and slow to decode).

Memory: a scan worker holds one frame at a time; a reader holds a file descriptor and the (memory-mapped) entry
table, and reads one entry per sample with ``os.pread`` -- nothing per clip.

Integrity: ``meta.json`` records the sha256 of ``entries.npy`` and of its own content, checked when the cache is
opened (a mismatch is a :class:`CacheIntegrityError` naming the file); every entry has its length and CRC-32 in
the entry table. A short read, a CRC mismatch or an entry
that does not decode to the cached size raises :class:`CacheEntryError`, which names the cache file, the clip,
the entry's row and byte offset and the source JPEG it replaces. It is an error, not a fallback to the JPEG: a
corrupt cache is a broken disk or an interrupted copy, and training on silently mixed inputs would hide it.
Rebuild with ``moedrive data index ROOT --cache`` (or train with ``data.dataset.cache=false``).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import logging
import os
import shutil
import time
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from moedrive.data.bench2drive.camera import camera_resize
from moedrive.data.bench2drive.errors import IndexFormatError, IndexIntegrityError
from moedrive.data.bench2drive.layout import CAMERA_DIR
from moedrive.data.bench2drive.stored import ScanOptions, StoredIndex
from moedrive.runs import atomic_write_text

log = logging.getLogger(__name__)

CACHE_FORMATS = ("jpeg", "raw", "png", "webp")
DEFAULT_FORMAT = "jpeg"
DEFAULT_QUALITY = 90
"""JPEG quality of the cache. On the benchmark's photo-like 1600x900 frames the re-encoded 256x900 frame is a fifth
of the source JPEG's bytes and differs from the decoded source by 5.4 grey levels RMS (4.4 at quality 95, for 45 %
more bytes): the fine texture and sensor noise are what JPEG drops (docs/performance.md, "Frame cache")."""
CACHE_VERSION = 3  # 3: meta.json records the sha256 of entries.npy and of itself
ENTRY_COLUMNS = ("clip", "offset", "length", "crc32", "frame", "source_bytes")


class CacheEntryError(IndexFormatError):
    """A cache entry is truncated, garbled or not the cached size (the message names the entry)."""


class CacheIntegrityError(CacheEntryError, IndexIntegrityError):
    """The cache's meta.json or entries.npy differs from the sha256 recorded when it was written."""


def user_cache_base() -> Path:
    """``$XDG_CACHE_HOME/moedrive``, else ``~/.cache/moedrive``."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "moedrive"


def cache_directory(
    index_dir: str | os.PathLike[str],
    camera: str,
    image_size: Sequence[int],
    crop: Sequence[int] | None,
    *,
    root: str | os.PathLike[str] | None = None,
    cache_dir: str | os.PathLike[str] | None = None,
) -> Path:
    """The folder of one cache variant (see the module docstring for the layout)."""
    index_path = Path(index_dir).expanduser().resolve()
    root_path = Path(root).expanduser().resolve() if root is not None else index_path
    key = hashlib.sha256(f"{root_path}\0{index_path}".encode()).hexdigest()[:12]
    base = Path(cache_dir).expanduser() if cache_dir is not None else user_cache_base()
    name = f"{camera}_{int(image_size[0])}x{int(image_size[1])}"
    if crop is not None:
        name += "_crop-" + "-".join(str(int(v)) for v in crop)
    return base / "frames" / f"{root_path.name or 'root'}-{key}" / name


@dataclass(frozen=True)
class CacheSpec:
    """Where, at which size and in which format a scan also writes each clip's sample frames."""

    directory: str
    image_size: tuple[int, int]
    crop: tuple[int, int, int, int] | None = None
    format: str = DEFAULT_FORMAT
    quality: int = DEFAULT_QUALITY


def prepare_cache(
    root: str | os.PathLike[str],
    index_dir: str | os.PathLike[str],
    camera: str,
    image_size: Sequence[int],
    crop: Sequence[int] | None,
    *,
    cache_dir: str | os.PathLike[str] | None = None,
    fmt: str = DEFAULT_FORMAT,
    quality: int = DEFAULT_QUALITY,
) -> CacheSpec:
    """Create (empty) the variant folder a scan writes into; an existing variant is invalidated first, so a
    half-rebuilt cache is never read."""
    if fmt not in CACHE_FORMATS:
        raise ValueError(f"unknown frame cache format {fmt!r}; choose one of {CACHE_FORMATS}")
    if not 1 <= int(quality) <= 100:
        raise ValueError(f"frame cache quality must be 1..100, got {quality!r}")
    directory = cache_directory(index_dir, camera, image_size, crop, root=root, cache_dir=cache_dir)
    if directory.exists():  # ours: <base>/frames/<root>-<key>/<variant>
        shutil.rmtree(directory)
    directory.mkdir(parents=True, exist_ok=True)
    return CacheSpec(
        str(directory),
        (int(image_size[0]), int(image_size[1])),
        None if crop is None else tuple(int(v) for v in crop),  # type: ignore[arg-type]
        fmt,
        int(quality),
    )


# --- encoding -----------------------------------------------------------------------------------------------------
def encode_frame(image: Image.Image | np.ndarray, fmt: str, quality: int = DEFAULT_QUALITY) -> bytes:
    """One frame (PIL RGB image or ``uint8 [H, W, 3]``) as the bytes of a cache entry."""
    if fmt == "raw":
        array = np.asarray(image)
        return np.ascontiguousarray(array.transpose(2, 0, 1)).tobytes()
    if isinstance(image, np.ndarray):
        image = Image.fromarray(image)
    buffer = io.BytesIO()
    if fmt == "jpeg":
        image.save(buffer, format="JPEG", quality=quality)
    elif fmt == "png":
        image.save(buffer, format="PNG", compress_level=1)  # level 1: the size barely shrinks above it
    elif fmt == "webp":
        image.save(buffer, format="WEBP", lossless=True, method=0)
    else:
        raise ValueError(f"unknown frame cache format {fmt!r}; choose one of {CACHE_FORMATS}")
    return buffer.getvalue()


def decode_frame(data: bytes, fmt: str, shape: tuple[int, int], out: np.ndarray | None = None) -> np.ndarray:
    """``uint8 [3, H, W]`` of one cache entry (written into ``out`` when given).

    Raises:
        ValueError: the bytes do not decode to an RGB frame of ``shape`` (the caller names the entry).
    """
    height, width = shape
    if out is None:
        out = np.empty((3, height, width), dtype=np.uint8)
    if fmt == "raw":
        if len(data) != 3 * height * width:
            raise ValueError(f"{len(data)} bytes, not 3x{height}x{width}")
        out[...] = np.frombuffer(data, dtype=np.uint8).reshape(3, height, width)
        return out
    try:
        image = Image.open(io.BytesIO(data))
        image.load()
    except (OSError, SyntaxError, ValueError) as exc:
        raise ValueError(f"cannot decode {fmt}: {exc}") from None
    if image.size != (width, height):
        raise ValueError(f"decodes to {image.size[0]}x{image.size[1]}, not {width}x{height}")
    if image.mode != "RGB":
        image = image.convert("RGB")
    for channel, band in enumerate("RGB"):  # PIL packs one band at a time: cheaper than numpy's transpose
        out[channel] = np.frombuffer(image.tobytes("raw", band), dtype=np.uint8).reshape(height, width)
    return out


class ClipFrameWriter:
    """Appends one clip's frames to ``<clip>.frames``, one at a time (memory: one frame), then writes its entry
    rows. Temporary names until :meth:`close`; :meth:`abort` removes them (a clip that fails its scan)."""

    def __init__(self, spec: CacheSpec, clip: str) -> None:
        self.spec, self.clip = spec, clip
        directory = Path(spec.directory)
        self.path = directory / f"{clip}.frames"
        self._tmp = directory / f".{clip}.frames.{os.getpid()}.tmp"
        self._file = open(self._tmp, "wb")  # noqa: SIM115 - closed in close()/abort()
        self._rows: list[tuple[int, int, int, int, int]] = []
        self._offset = 0

    def add(self, image: Image.Image | np.ndarray, frame: int, source_bytes: int = 0) -> None:
        data = encode_frame(image, self.spec.format, self.spec.quality)
        self._file.write(data)
        self._rows.append((self._offset, len(data), zlib.crc32(data), int(frame), int(source_bytes)))
        self._offset += len(data)

    def close(self) -> None:
        self._file.close()
        rows = np.array(self._rows, dtype=np.int64).reshape(-1, len(ENTRY_COLUMNS) - 1)
        entries = np.concatenate([np.zeros((len(rows), 1), np.int64), rows], axis=1)
        tmp_entries = self._tmp.with_name(f".{self.clip}.entries.{os.getpid()}.tmp.npy")
        np.save(tmp_entries, entries, allow_pickle=False)
        os.replace(self._tmp, self.path)
        os.replace(tmp_entries, self.path.with_suffix(".entries.npy"))

    def abort(self) -> None:
        self._file.close()
        self._tmp.unlink(missing_ok=True)


def _variant(image_size: Sequence[int], crop: Sequence[int] | None) -> dict[str, Any]:
    return {
        "image_size": [int(v) for v in image_size],
        "crop": None if crop is None else [int(v) for v in crop],
    }


def _resize(camera: str) -> dict[str, Any]:
    """``{"resize": ...}`` for a camera option with its own resize (``tcp_three``): a cache written before
    (PIL's bilinear) or with another resize is not reused; the front camera's caches keep their metadata."""
    resize = camera_resize(camera)
    return {} if resize is None else {"resize": resize}


def write_cache_meta(
    directory: Path,
    index: StoredIndex,
    image_size: Sequence[int],
    crop: Sequence[int] | None,
    fmt: str | None = None,
    quality: int | None = None,
) -> dict[str, Any]:
    """Merge the clips' entry rows into ``entries.npy`` (index sample order) and write ``meta.json``, which ties
    the variant to the index's ``build_id``. Returns the meta (with the cache's byte counts)."""
    directory = Path(directory)
    parts, clips, frames_bytes, source_bytes = [], {}, 0, 0
    for k, clip in enumerate(index.clips):
        rows = np.load(directory / f"{clip.name}.entries.npy", allow_pickle=False)
        if rows.shape != (clip.n_samples, len(ENTRY_COLUMNS)):
            raise IndexFormatError(
                f"frame cache {directory}: {clip.name}.entries.npy has {rows.shape[0]} rows, the index "
                f"{clip.n_samples} samples"
            )
        rows[:, 0] = k
        parts.append(rows)
        size = (directory / f"{clip.name}.frames").stat().st_size
        clips[clip.name] = {"n_samples": clip.n_samples, "bytes": size}
        frames_bytes += size
        source_bytes += int(rows[:, 5].sum())
    entries = np.concatenate(parts) if parts else np.zeros((0, len(ENTRY_COLUMNS)), np.int64)
    tmp = directory / f".entries.{os.getpid()}.tmp.npy"
    np.save(tmp, entries, allow_pickle=False)
    entries_sha256 = _file_sha256(tmp)
    os.replace(tmp, directory / "entries.npy")
    meta = {
        "version": CACHE_VERSION,
        "build_id": index.build_id,
        "root": index.meta.get("root"),
        "index_dir": str(index.index_dir),
        "camera": index.options.camera,
        **_variant(image_size, crop),
        **_resize(index.options.camera),
        "format": fmt or DEFAULT_FORMAT,
        "quality": quality if quality is not None else DEFAULT_QUALITY,
        "n_samples": int(entries.shape[0]),
        "bytes": frames_bytes,
        "source_jpeg_bytes": source_bytes,
        "written": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "clips": clips,
        "entries_sha256": entries_sha256,
    }
    meta["meta_sha256"] = _meta_digest(meta)
    atomic_write_text(directory / "meta.json", json.dumps(meta, indent=1))
    return meta


def _file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            digest.update(chunk)
    return digest.hexdigest()


def _meta_digest(meta: dict[str, Any]) -> str:
    body = {k: v for k, v in meta.items() if k != "meta_sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def index_command(index: Any, image_size: Sequence[int], crop: Sequence[int] | None) -> str:
    """The whole ``moedrive data index`` command that builds this index's frame cache: its root, the cache's size
    and crop, and every scan option that differs from the default (simulator clips need ``--no-teacher
    --scenario-table embedded``; without them the scan keeps none of their clips)."""
    import shlex

    options, default = index.options, ScanOptions()
    words = ["moedrive", "data", "index", shlex.quote(str(index.meta.get("root") or "ROOT")), "--cache"]
    words += ["--image-size", *map(str, image_size)] + (["--crop", *map(str, crop)] if crop else [])
    if options.camera != default.camera:
        words += ["--camera", shlex.quote(options.camera)]
    if not options.teacher:
        words.append("--no-teacher")
    if options.scenario_table != default.scenario_table:
        words += ["--scenario-table", options.scenario_table]
    if options.nan_heading != default.nan_heading:
        words += ["--nan-heading", options.nan_heading]
    return " ".join(words)


def verify_cache(directory: Path, meta: dict[str, Any]) -> None:
    """Check the variant's meta.json and entries.npy against the sha256 recorded when they were written (each
    frame's bytes carry their own CRC-32, checked on every read).

    Raises:
        CacheIntegrityError: naming the file whose bytes changed.
    """
    checks = (
        (directory / "meta.json", _meta_digest(meta), meta.get("meta_sha256"), "the cache metadata"),
        (directory / "entries.npy", None, meta.get("entries_sha256"), "the cache's entry table"),
    )
    for path, actual, recorded, what in checks:
        actual = actual if actual is not None else _file_sha256(path)
        if actual != recorded:
            raise CacheIntegrityError(
                f"frame cache file {path} fails its content check (sha256 {actual[:16]}, recorded "
                f"{str(recorded)[:16]}): {what} changed after it was written; rebuild the cache with "
                "`moedrive data index ROOT --cache` or train with data.dataset.cache=false"
            )


# --- reading ------------------------------------------------------------------------------------------------------
class FrameCache:
    """Read access to one cache variant: one ``os.pread`` of one entry per sample, CRC-checked, decoded into the
    caller's buffer. File descriptors are opened lazily, per process (a loader worker reopens its own)."""

    MAX_OPEN = 32
    """File descriptors kept open per process (least recently opened closed first)."""

    def __init__(self, directory: Path, clip_names: list[str], clip_starts: list[int], meta: dict[str, Any]):
        self.directory = Path(directory)
        self.clip_names = clip_names
        self.clip_starts = np.asarray(clip_starts, dtype=np.int64)
        self.meta = meta
        self.format: str = meta["format"]
        self.shape = (int(meta["image_size"][0]), int(meta["image_size"][1]))
        self._meta_stamp = os.stat(self.directory / "meta.json").st_mtime_ns
        self._entries: np.ndarray | None = None
        self._fds: dict[int, int] = {}

    @classmethod
    def open(
        cls,
        index: StoredIndex,
        image_size: Sequence[int],
        crop: Sequence[int] | None,
        *,
        cache_dir: str | os.PathLike[str] | None = None,
    ) -> FrameCache | None:
        """The matching, complete cache variant of ``index``, or ``None`` (with the reason logged)."""
        directory = cache_directory(
            index.index_dir,
            index.options.camera,
            image_size,
            crop,
            root=index.meta.get("root"),
            cache_dir=cache_dir,
        )
        meta_path = directory / "meta.json"
        if not meta_path.is_file():
            log.warning(
                "no frame cache in %s: decoding JPEGs (build one with `%s`)",
                directory,
                index_command(index, image_size, crop),
            )
            return None
        try:
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise IndexFormatError(f"frame cache {meta_path} is unreadable ({exc}): rebuild it") from exc
        want = {
            "version": CACHE_VERSION,
            "build_id": index.build_id,
            "camera": index.options.camera,
            **_variant(image_size, crop),
            **_resize(index.options.camera),
        }
        clips = {name: c.get("n_samples") for name, c in meta.get("clips", {}).items()}
        if any(meta.get(k) != v for k, v in want.items()) or clips != {
            c.name: c.n_samples for c in index.clips
        }:
            differ = [f"{k}={meta.get(k)!r} (want {v!r})" for k, v in want.items() if meta.get(k) != v]
            log.warning(
                "frame cache in %s belongs to another index build%s: ignored, decoding JPEGs",
                directory,
                f" ({', '.join(differ)})" if differ else "",
            )
            return None
        missing = [c.name for c in index.clips if not (directory / f"{c.name}.frames").is_file()]
        if missing or not (directory / "entries.npy").is_file():
            log.warning(
                "frame cache in %s lacks %d clip files (e.g. %s): ignored",
                directory,
                len(missing),
                missing[0] if missing else "entries.npy",
            )
            return None
        verify_cache(directory, meta)  # a corrupt cache is an error, not a silent fallback (see above)
        return cls(directory, [c.name for c in index.clips], [c.start for c in index.clips], meta)

    @property
    def entries(self) -> np.ndarray:
        if self._entries is None:
            if os.stat(self.directory / "meta.json").st_mtime_ns != self._meta_stamp:
                raise IndexFormatError(
                    f"frame cache {self.directory} was rewritten while in use: recreate the dataset"
                )
            self._entries = np.load(self.directory / "entries.npy", mmap_mode="r", allow_pickle=False)
        return self._entries

    def _fd(self, clip: int) -> int:
        fd = self._fds.get(clip)
        if fd is None:
            if len(self._fds) >= self.MAX_OPEN:
                os.close(self._fds.pop(next(iter(self._fds))))
            fd = os.open(self.directory / f"{self.clip_names[clip]}.frames", os.O_RDONLY)
            self._fds[clip] = fd
        return fd

    def read_bytes(self, clip: int, row: int) -> bytes:
        """The checked bytes of the clip's ``row``-th entry (what a GPU-decoding loader ships)."""
        entry = self.entries[int(self.clip_starts[clip]) + row]
        offset, length, crc = int(entry[1]), int(entry[2]), int(entry[3])
        data = os.pread(self._fd(clip), length, offset)
        if len(data) != length:
            self._fail(clip, row, entry, f"truncated: {len(data)} of {length} bytes")
        actual = zlib.crc32(data)
        if actual != crc:
            self._fail(clip, row, entry, f"garbled: crc32 {actual:08x}, expected {crc:08x}")
        return data

    def read_into(self, clip: int, row: int, out: np.ndarray) -> np.ndarray:
        """Decode the clip's ``row``-th sample frame into ``out`` (``uint8 [3, H, W]``)."""
        data = self.read_bytes(clip, row)
        try:
            return decode_frame(data, self.format, self.shape, out)
        except ValueError as exc:
            self._fail(clip, row, self.entries[int(self.clip_starts[clip]) + row], str(exc))
            raise  # unreachable

    def frame(self, clip: int, row: int) -> np.ndarray:
        """``uint8 [3, H, W]`` of the clip's ``row``-th sample (a new array)."""
        return self.read_into(clip, row, np.empty((3, *self.shape), dtype=np.uint8))

    def _fail(self, clip: int, row: int, entry: np.ndarray, what: str) -> None:
        name = self.clip_names[clip]
        source = f"{name}/{CAMERA_DIR}/{self.meta.get('camera')}/{int(entry[4]):05d}.jpg"
        raise CacheEntryError(
            f"frame cache entry {row} of clip {name} ({self.directory / (name + '.frames')}, byte "
            f"{int(entry[1])}, {int(entry[2])} bytes; source {source}) is {what}; rebuild the cache with "
            "`moedrive data index ROOT --cache` or train with data.dataset.cache=false"
        )

    def close(self) -> None:
        for fd in self._fds.values():
            os.close(fd)
        self._fds.clear()

    def __del__(self) -> None:
        with contextlib.suppress(Exception):  # at interpreter shutdown os may be gone
            self.close()

    def __getstate__(self) -> dict[str, Any]:  # loader workers open their own descriptors and map
        return {**self.__dict__, "_fds": {}, "_entries": None}

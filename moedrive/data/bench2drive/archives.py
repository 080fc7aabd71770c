"""Clip archives as Bench2Drive publishes them: check each against its published sha256, extract safely.

Bench2Drive publishes one ``<clip>.tar.gz`` per clip and a clip list JSON with each archive's sha256 and
size (``docs/bench2drive_base_1000.json``, ``bench2drive_mini_10.json``, ``bench2drive_full+sup_13638.json``
in the Bench2Drive repository)::

    {"Accident_Town03_Route156_Weather0.tar.gz": {"sha256": "09780c...", "size": 264497958}, ...}

:func:`load_clip_list` reads that mapping, and also a list of ``{"name": ..., "sha256": ..., "size": ...}``
objects (``size`` optional; ``name`` with or without ``.tar.gz``). :func:`verify_archives` hashes every listed
archive found under a folder (also in sub-folders, as a Hugging Face snapshot lays them out) and reports each
missing, wrong-size or wrong-hash archive by name. :func:`extract_archives` extracts only verified archives,
each into a temp folder inside the output root that is renamed to the clip's name once complete (a killed
extraction leaves no half clip under a clip's name; a re-run skips clips already there without re-hashing).

Extraction trusts nothing in the archive, and not tarfile's ``filter="data"`` either (bypassable on some
Python point releases): every symlink, hardlink, device, fifo and sparse member is refused (Bench2Drive's
clips hold none), every member's final path is resolved and must lie inside the temp folder, files are
created with ``O_EXCL | O_NOFOLLOW``, and an archive may expand to a byte budget (:class:`ExtractLimits`:
by default :data:`DEFAULT_EXPAND_RATIO` times its listed size) and a member count. The archive is read as a
stream, each member checked before any of its bytes is written, so a refused member's data is never even
decompressed. The temp folder is removed on any failure, ``KeyboardInterrupt`` or SIGTERM; one left by a
``kill -9`` is removed by the next run.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import re
import shutil
import signal
import tarfile
import threading
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

ARCHIVE_SUFFIX = ".tar.gz"
_CHUNK = 1 << 20


class ClipListError(ValueError):
    """The clip list JSON is missing, not JSON, or not in a known format (the message says which)."""


class UnsafeArchiveError(ValueError):
    """An archive member is a link, device or fifo, would be written outside the clip folder, or exceeds the
    archive's byte or member budget (the message names the archive, the member and the reason)."""


@dataclass(frozen=True)
class ListedArchive:
    """One entry of the published clip list."""

    name: str  # archive file name, e.g. Accident_Town03_Route156_Weather0.tar.gz
    sha256: str
    size: int | None = None

    @property
    def clip(self) -> str:
        """The clip folder the archive holds (its name without ``.tar.gz``)."""
        return self.name[: -len(ARCHIVE_SUFFIX)] if self.name.endswith(ARCHIVE_SUFFIX) else self.name


@dataclass(frozen=True)
class ArchiveCheck:
    """The verdict on one listed archive: ``status`` is ``ok``, ``missing``, ``size`` or ``sha256``."""

    entry: ListedArchive
    path: Path | None
    status: str
    detail: str = ""

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    def line(self) -> str:
        return f"{self.status:>7}  {self.entry.name}" + (f"  ({self.detail})" if self.detail else "")


def _hex(value: object) -> bool:
    return isinstance(value, str) and len(value) == 64 and all(c in "0123456789abcdef" for c in value.lower())


def _entry(name: object, sha256: object, size: object, where: str) -> ListedArchive:
    if not isinstance(name, str) or not name or "/" in name or "\\" in name or name in (".", ".."):
        raise ClipListError(f"{where}: archive name must be a plain file name, got {name!r}")
    if not _hex(sha256):
        raise ClipListError(f"{where}: sha256 of {name!r} must be 64 hex digits, got {sha256!r}")
    if size is not None and (isinstance(size, bool) or not isinstance(size, int) or size < 0):
        raise ClipListError(f"{where}: size of {name!r} must be a non-negative integer, got {size!r}")
    full = name if name.endswith(ARCHIVE_SUFFIX) else name + ARCHIVE_SUFFIX
    return ListedArchive(full, str(sha256).lower(), size)


def load_clip_list(path: str | os.PathLike[str]) -> list[ListedArchive]:
    """The archives a clip list JSON names, in name order (see the module docstring for the formats).

    Raises:
        ClipListError: unreadable file, invalid JSON, an unknown layout or a malformed entry (named).
    """
    path = Path(path)
    try:
        payload = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ClipListError(f"clip list {str(path)!r} does not exist") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ClipListError(f"clip list {str(path)!r} is not readable JSON: {exc}") from None
    entries: list[ListedArchive] = []
    if isinstance(payload, dict):  # Bench2Drive's layout: {archive: {"sha256", "size"}}
        for name, info in payload.items():
            if not isinstance(info, dict) or "sha256" not in info:
                raise ClipListError(f"{path}: entry {name!r} must be an object with 'sha256' (and 'size')")
            entries.append(_entry(name, info["sha256"], info.get("size"), str(path)))
    elif isinstance(payload, list):  # [{"name", "sha256", "size"?}]
        for k, info in enumerate(payload):
            if not isinstance(info, dict) or "name" not in info or "sha256" not in info:
                raise ClipListError(f"{path}: item {k} must be an object with 'name' and 'sha256'")
            entries.append(_entry(info["name"], info["sha256"], info.get("size"), str(path)))
    else:
        raise ClipListError(
            f"{path}: expected {{archive: {{sha256, size}}}} or [{{name, sha256}}], got a JSON "
            f"{type(payload).__name__}"
        )
    names = [e.name for e in entries]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise ClipListError(f"{path}: archives listed twice: {duplicates[:5]}")
    if not entries:
        raise ClipListError(f"{path}: lists no archive")
    return sorted(entries, key=lambda e: e.name)


def sha256_of(path: str | os.PathLike[str]) -> str:
    """The sha256 hex digest of a file, read in 1 MiB chunks."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


def _locate(archives_dir: Path, names: Iterable[str]) -> dict[str, Path]:
    """Where each archive is: ``archives_dir/<name>``, else the one file of that name below it."""
    wanted = set(names)
    found = {n: archives_dir / n for n in wanted if (archives_dir / n).is_file()}
    missing = wanted - set(found)
    if missing:
        for dirpath, _dirs, files in os.walk(archives_dir):
            for name in missing.intersection(files):
                found.setdefault(name, Path(dirpath) / name)
    return found


def verify_archives(
    archives_dir: str | os.PathLike[str],
    entries: list[ListedArchive],
    progress: Callable[[ArchiveCheck], None] | None = None,
) -> list[ArchiveCheck]:
    """Check every listed archive (size first, then the sha256 of its bytes); one verdict per entry."""
    checks = []
    for check in _checks(archives_dir, entries):
        if progress is not None:
            progress(check)
        checks.append(check)
    return checks


def _checks(archives_dir: str | os.PathLike[str], entries: list[ListedArchive]) -> Iterator[ArchiveCheck]:
    base = Path(archives_dir)
    if not base.is_dir():
        raise ClipListError(f"archive folder {str(base)!r} is not a folder")
    paths = _locate(base, [e.name for e in entries])
    for entry in entries:
        yield _check(entry, paths.get(entry.name), base)


def _check(entry: ListedArchive, path: Path | None, base: Path) -> ArchiveCheck:
    if path is None:
        return ArchiveCheck(entry, None, "missing", f"not found under {base}")
    if entry.size is not None and (size := path.stat().st_size) != entry.size:
        return ArchiveCheck(entry, path, "size", f"{size} bytes, published {entry.size}")
    if (digest := sha256_of(path)) != entry.sha256:
        return ArchiveCheck(entry, path, "sha256", f"{digest}, published {entry.sha256}")
    return ArchiveCheck(entry, path, "ok")


DEFAULT_EXPAND_RATIO = 20.0
"""Default budget of one archive's extracted bytes: this many times its size (Bench2Drive's clips are JPEGs, PNGs,
gzipped JSON and npz files that gzip barely shrinks: they expand to about 1.1x)."""
MIN_BUDGET_BYTES = 1 << 20
"""The smallest size budget (a tiny archive's tar headers and padding may compress more than its content)."""
DEFAULT_MAX_MEMBERS = 200_000
"""Default budget of members per archive (a Bench2Drive clip holds a few tens of files per frame)."""


class ExtractionInterrupted(BaseException):
    """SIGTERM arrived during an extraction (raised in the main thread so the temp folder is removed)."""

    def __init__(self, signum: int) -> None:
        self.signum = signum
        super().__init__(f"interrupted by signal {signal.Signals(signum).name}")


@dataclass(frozen=True)
class ExtractLimits:
    """What one archive may expand to: ``max_bytes`` (an absolute budget) or ``expand_ratio`` times the listed
    size (the archive's own size when the list gives none), and at most ``max_members`` members."""

    expand_ratio: float = DEFAULT_EXPAND_RATIO
    max_bytes: int | None = None
    max_members: int = DEFAULT_MAX_MEMBERS

    def __post_init__(self) -> None:
        if not math.isfinite(self.expand_ratio) or self.expand_ratio <= 0:
            raise ValueError(f"expand ratio must be a finite number > 0, got {self.expand_ratio!r}")
        if self.max_bytes is not None and self.max_bytes <= 0:
            raise ValueError(f"max bytes must be > 0, got {self.max_bytes!r}")
        if self.max_members <= 0:
            raise ValueError(f"max members must be > 0, got {self.max_members!r}")

    def budget(self, listed_size: int | None, archive_size: int) -> tuple[int, str]:
        """The byte budget of one archive and where it comes from (for the refusal message)."""
        if self.max_bytes is not None:
            return self.max_bytes, "--max-bytes"
        size = listed_size if listed_size is not None else archive_size
        what = "listed" if listed_size is not None else "archive's"
        budget = max(MIN_BUDGET_BYTES, int(self.expand_ratio * size))
        return budget, f"{self.expand_ratio:g} x the {what} {size} bytes"


def _kind(member: tarfile.TarInfo) -> str | None:
    """What forbids the member (``None``: a plain file or folder)."""
    if member.issym():
        return f"a symlink (-> {member.linkname!r})"
    if member.islnk():
        return f"a hardlink (-> {member.linkname!r})"
    if member.ischr() or member.isblk():
        return "a device"
    if member.isfifo():
        return "a fifo"
    if member.issparse():
        return "a sparse file"
    if member.isdir() or member.isreg():
        return None
    return f"of tar type {member.type!r}"


def _member_parts(archive: Path, member: tarfile.TarInfo) -> tuple[str, ...]:
    """The member's path as folder names below the extraction folder (refusing anything that leaves it)."""
    raw = member.name
    name = PurePosixPath(raw)
    parts = tuple(p for p in name.parts if p != ".")
    if (
        not raw
        or "\0" in raw
        or name.is_absolute()
        or raw.startswith(("/", "\\"))
        or ".." in parts
        or (parts and ":" in parts[0] and len(parts[0]) == 2)  # a Windows drive letter
    ):
        raise UnsafeArchiveError(f"{archive.name}: member {raw!r} would be written outside the clip folder")
    return parts


def _inside(folder: str, path: str) -> bool:
    return path == folder or path.startswith(folder + os.sep)


def _write_member(archive: Path, tar: tarfile.TarFile, member: tarfile.TarInfo, path: str, room: int) -> int:
    """Copy one regular member's bytes to ``path`` (a new file, never through a link); returns the bytes
    written, never more than ``room``."""
    source = tar.extractfile(member)
    assert source is not None  # a regular member
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(path, flags, 0o644)
    except FileExistsError:
        raise UnsafeArchiveError(f"{archive.name}: member {member.name!r} appears twice") from None
    written = 0
    with os.fdopen(fd, "wb") as out, source:
        while chunk := source.read(min(_CHUNK, room - written + 1)):
            if written + len(chunk) > room:  # more data than the header said: never past the budget
                raise UnsafeArchiveError(
                    f"{archive.name}: member {member.name!r} holds more than its {member.size} bytes"
                )
            out.write(chunk)
            written += len(chunk)
    return written


def _extract_into(archive: Path, tmp: Path, budget: int, why: str, max_members: int) -> list[tuple[str, ...]]:
    """Stream the archive's members into ``tmp``, checking each before anything of it is written: only
    regular files and folders, every final path (links resolved) inside ``tmp``, at most ``budget`` bytes
    and ``max_members`` members. Does not use tarfile's extraction filters (bypassable on some Python
    releases): no link is ever created, and every file is opened with ``O_EXCL | O_NOFOLLOW``."""
    root = os.path.realpath(tmp)
    total, count, names = 0, 0, []
    with tarfile.open(archive, "r|*") as tar:  # a stream: a refused member's data is never decompressed
        for member in tar:
            count += 1
            if count > max_members:
                raise UnsafeArchiveError(
                    f"{archive.name}: more than {max_members} members (member {member.name!r}); raise "
                    "--max-members if the archive is trusted"
                )
            parts = _member_parts(archive, member)
            kind = _kind(member)
            if kind is not None:
                raise UnsafeArchiveError(
                    f"{archive.name}: member {member.name!r} is {kind}; Bench2Drive clips hold only files "
                    "and folders"
                )
            if member.isreg() and total + member.size > budget:
                raise UnsafeArchiveError(
                    f"{archive.name}: member {member.name!r} ({member.size} bytes) would take the extracted "
                    f"size to {total + member.size} bytes, past the budget of {budget} bytes ({why}; "
                    "raise --max-expand-ratio or --max-bytes if the archive is trusted)"
                )
            if not parts:
                continue  # the archive's "." folder
            names.append(parts)
            path = os.path.join(root, *parts)
            parent = path if member.isdir() else os.path.dirname(path)
            os.makedirs(parent, exist_ok=True)
            final = os.path.realpath(path)  # nothing here is a link; checked all the same
            if not (_inside(root, final) and _inside(root, os.path.realpath(parent))):
                raise UnsafeArchiveError(
                    f"{archive.name}: member {member.name!r} resolves to {final}, outside the clip folder"
                )
            if member.isreg():
                total += _write_member(archive, tar, member, path, budget - total)
    return names


@contextlib.contextmanager
def _sigterm_raises() -> Iterator[None]:
    """Within the block SIGTERM raises :class:`ExtractionInterrupted` (main thread only), so ``finally``
    clauses run and the temp folder goes; the previous handler is restored afterwards."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, _frame: object) -> None:
        raise ExtractionInterrupted(signum)

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


_TMP_NAME = re.compile(r"^\.(?P<clip>.+)\.extracting-(?P<pid>[0-9]+)$")


def remove_stale_temp_folders(out_root: str | os.PathLike[str]) -> list[Path]:
    """Remove the ``.<clip>.extracting-<pid>`` folders of extractions whose process is gone (a ``kill -9``);
    returns them."""
    from moedrive.run_folder import pid_alive

    removed = []
    out = Path(out_root)
    with contextlib.suppress(FileNotFoundError), os.scandir(out) as entries:
        for entry in entries:
            match = _TMP_NAME.match(entry.name)
            if match and not pid_alive(int(match.group("pid"))) and entry.is_dir(follow_symlinks=False):
                shutil.rmtree(entry.path, ignore_errors=True)
                removed.append(out / entry.name)
    return removed


def extract_archive(
    archive: Path,
    clip: str,
    out_root: Path,
    limits: ExtractLimits | None = None,
    listed_size: int | None = None,
) -> Path:
    """Extract one archive into ``out_root/.<clip>.extracting-<pid>`` and rename the clip folder into place.

    The archive may hold the clip folder itself (``<clip>/anno/...``, Bench2Drive's layout) or its contents
    (``anno/...``). Only regular files and folders are accepted, within a byte and member budget
    (:class:`ExtractLimits`). The temp folder is removed on any failure, KeyboardInterrupt or SIGTERM.

    Raises:
        UnsafeArchiveError: a link, device, fifo or escaping member, or a budget exceeded (named).
        tarfile.TarError, OSError: an unreadable archive or a failed write.
        ExtractionInterrupted, KeyboardInterrupt: SIGTERM / SIGINT arrived (nothing is left behind).
    """
    limits = limits or ExtractLimits()
    budget, why = limits.budget(listed_size, archive.stat().st_size)
    target = out_root / clip
    tmp = out_root / f".{clip}.extracting-{os.getpid()}"
    with _sigterm_raises():  # SIGTERM now raises: the finally below runs (and is not cut short by it)
        try:
            shutil.rmtree(tmp, ignore_errors=True)
            tmp.mkdir(parents=True)
            names = _extract_into(archive, tmp, budget, why, limits.max_members)
            top = {parts[0] for parts in names}
            source = tmp / clip if top == {clip} and (tmp / clip).is_dir() else tmp
            if os.path.lexists(target):
                raise UnsafeArchiveError(f"{archive.name}: {target} appeared meanwhile; not replaced")
            os.rename(source, target)
        finally:
            try:
                shutil.rmtree(tmp, ignore_errors=True)
            except ExtractionInterrupted:  # a second SIGTERM during the clean-up: finish it first
                shutil.rmtree(tmp, ignore_errors=True)
                raise
    return target


@dataclass(frozen=True)
class ExtractResult:
    """What :func:`extract_archives` did with one listed archive."""

    check: ArchiveCheck
    status: str  # extracted, present (skipped: already there), refused (not verified), failed
    detail: str = ""

    def line(self) -> str:
        return f"{self.status:>9}  {self.check.entry.name}" + (f"  ({self.detail})" if self.detail else "")


def extract_archives(
    archives_dir: str | os.PathLike[str],
    entries: list[ListedArchive],
    out_root: str | os.PathLike[str],
    progress: Callable[[ExtractResult], None] | None = None,
    limits: ExtractLimits | None = None,
) -> list[ExtractResult]:
    """Verify every listed archive and extract the verified ones into ``out_root`` (one clip folder each).

    Temp folders of earlier extractions whose process is gone (``kill -9``) are removed first. A refused
    archive is a ``failed`` result naming the member and the reason; SIGTERM and KeyboardInterrupt stop the
    whole run (raised as :class:`ExtractionInterrupted` / ``KeyboardInterrupt``) after removing the temp
    folder."""
    base, out = Path(archives_dir), Path(out_root)
    if not base.is_dir():
        raise ClipListError(f"archive folder {str(base)!r} is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    remove_stale_temp_folders(out)
    paths = _locate(base, [e.name for e in entries])
    results = []
    for entry in entries:  # one archive at a time: verified, then extracted
        clip = entry.clip
        if (out / clip).exists():  # extracted by an earlier run (a clip folder appears only when complete)
            check = ArchiveCheck(entry, paths.get(entry.name), "ok", "not re-verified")
            result = ExtractResult(check, "present", f"{out / clip} exists; not replaced")
        elif not (check := _check(entry, paths.get(entry.name), base)).ok:
            result = ExtractResult(check, "refused", f"{check.status}: {check.detail}")
        else:
            assert check.path is not None
            try:
                extract_archive(check.path, clip, out, limits, entry.size)
                result = ExtractResult(check, "extracted")
            except UnsafeArchiveError as exc:
                result = ExtractResult(check, "failed", str(exc))
            except (tarfile.TarError, OSError, EOFError, zlib.error) as exc:
                result = ExtractResult(check, "failed", f"cannot extract: {exc}")
        if progress is not None:
            progress(result)
        results.append(result)
    return results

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
extraction leaves no half clip under a clip's name; a re-run skips clips already there without re-hashing),
and refuses any member that would land outside it (absolute paths, ``..``, links pointing out, devices).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tarfile
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

ARCHIVE_SUFFIX = ".tar.gz"
_CHUNK = 1 << 20


class ClipListError(ValueError):
    """The clip list JSON is missing, not JSON, or not in a known format (the message says which)."""


class UnsafeArchiveError(ValueError):
    """An archive member would be written outside the extraction folder, or is a device/fifo."""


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


def _check_members(archive: Path, members: list[tarfile.TarInfo]) -> None:
    """Refuse what could escape the extraction folder (before anything is written)."""
    for member in members:
        name = PurePosixPath(member.name)
        if name.is_absolute() or ".." in name.parts or member.name.startswith(("/", "\\")):
            raise UnsafeArchiveError(f"{archive.name}: member {member.name!r} would be written outside ROOT")
        if member.issym() or member.islnk():
            target = PurePosixPath(member.linkname)
            resolved = target if member.islnk() else name.parent / target
            if target.is_absolute() or ".." in PurePosixPath(os.path.normpath(str(resolved))).parts:
                raise UnsafeArchiveError(
                    f"{archive.name}: link {member.name!r} -> {member.linkname!r} points outside ROOT"
                )
        if member.isdev() or member.isfifo():
            raise UnsafeArchiveError(f"{archive.name}: member {member.name!r} is a device or fifo")


def extract_archive(archive: Path, clip: str, out_root: Path) -> Path:
    """Extract one archive into ``out_root/.<clip>.extracting-<pid>`` and rename the clip folder into place.

    The archive may hold the clip folder itself (``<clip>/anno/...``, Bench2Drive's layout) or its contents
    (``anno/...``).

    Raises:
        UnsafeArchiveError: a member that would land outside the temp folder (nothing is extracted).
        tarfile.TarError, OSError: an unreadable archive or a failed write (the temp folder is removed).
    """
    target = out_root / clip
    tmp = out_root / f".{clip}.extracting-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        with tarfile.open(archive, "r:*") as tar:
            members = tar.getmembers()
            _check_members(archive, members)
            tar.extractall(tmp, members=members, filter="data")  # the stdlib's own guard as well
        top = {PurePosixPath(m.name).parts[0] for m in members if PurePosixPath(m.name).parts}
        source = tmp / clip if top == {clip} and (tmp / clip).is_dir() else tmp
        os.replace(source, target)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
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
) -> list[ExtractResult]:
    """Verify every listed archive and extract the verified ones into ``out_root`` (one clip folder each)."""
    base, out = Path(archives_dir), Path(out_root)
    if not base.is_dir():
        raise ClipListError(f"archive folder {str(base)!r} is not a folder")
    out.mkdir(parents=True, exist_ok=True)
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
                extract_archive(check.path, clip, out)
                result = ExtractResult(check, "extracted")
            except UnsafeArchiveError as exc:
                result = ExtractResult(check, "failed", str(exc))
            except (tarfile.TarError, OSError, EOFError) as exc:
                result = ExtractResult(check, "failed", f"cannot extract: {exc}")
        if progress is not None:
            progress(result)
        results.append(result)
    return results

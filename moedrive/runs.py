"""Files that survive crashes: atomic writes, strict JSON, and the run error family.

* :func:`atomic_open` (the one writer; :func:`atomic_write_bytes` / :func:`atomic_write_text` / :func:`write_json`
  use it): write to a temporary file in the target's own folder, flush and fsync it, then ``os.replace`` it over
  the target. A failed write (a full disk...) removes the temporary file, keeps the previous file and raises
  :class:`FileWriteError`, one line naming the file. A reader (or a re-run after a
  crash, a full disk or ``kill -9``) sees either the previous complete file or the new complete file, never a
  truncated one. The temporary file lives in the same folder because a rename is only atomic within one
  filesystem (a temp folder on another filesystem would turn the rename into a copy).
* :func:`write_json` writes *strict* JSON: a NaN or infinite figure becomes ``null`` (bare ``NaN`` is not JSON).
* :class:`RunError`: a run that ends with a non-zero exit status and one line (the CLI prints it).

A run folder's lock and its attempt records are :mod:`moedrive.run_folder`.
"""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
import re
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, BinaryIO


class RunError(RuntimeError):
    """A run that must end with a non-zero exit status and one line saying why (no traceback)."""

    exit_code = 1


# -- atomic writes ----------------------------------------------------------------------------------------------
#: ``errno`` values that mean "the disk (or the user's quota) is full".
DISK_FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})
#: The names :func:`temp_path_for` gives: ``.<target name>.<random characters>.tmp``.
TEMP_NAME = re.compile(r"^\..+\.[A-Za-z0-9_]+\.tmp$")


class FileWriteError(RunError, OSError):
    """A file could not be written (full disk, quota, I/O error). The previous version of the file is kept and
    no temporary file is left; the message is one line naming the file. ``errno`` is the underlying error's
    (``ENOSPC`` for a full disk, also when torch's zip writer reported it as a ``RuntimeError``)."""

    def __init__(self, message: str, path: Path, disk_full: bool = False, errno_: int | None = None) -> None:
        RunError.__init__(self, message)
        self.path = path
        self.disk_full = disk_full
        self.errno = errno_

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


def _error_chain(exc: BaseException) -> list[BaseException]:
    chain: list[BaseException] = []
    current: BaseException | None = exc
    while current is not None and current not in chain and len(chain) < 16:
        chain.append(current)
        current = current.__cause__ or current.__context__
    return chain


def is_disk_full(exc: BaseException) -> bool:
    """Whether ``exc`` (or an error it was raised from) says the disk or the quota is full.

    torch's zip writer turns the ``OSError`` of the file it writes to into a ``RuntimeError``, keeping the
    ``OSError`` as its context; writing by path, it says ``file write failed`` only.
    """
    for error in _error_chain(exc):
        if isinstance(error, FileWriteError) and error.disk_full:
            return True
        if isinstance(error, OSError) and error.errno in DISK_FULL_ERRNOS:
            return True
    return False


def _is_write_failure(exc: BaseException) -> bool:
    """An error that a failing disk or filesystem raises while writing (not a bug of the caller's)."""
    for error in _error_chain(exc):
        if isinstance(error, OSError):
            return True
        if isinstance(error, RuntimeError) and "write failed" in str(error):  # torch's zip writer
            return True
    return False


def _reason(exc: BaseException) -> str:
    if is_disk_full(exc):
        return os.strerror(errno.ENOSPC)
    for error in _error_chain(exc):
        if isinstance(error, OSError) and error.strerror:
            return error.strerror
    text = str(exc).strip()
    return text.splitlines()[0][:200] if text else type(exc).__name__


def write_failure(path: Path, exc: BaseException, what: str = "", error: type[FileWriteError] | None = None):
    """The one-line :class:`FileWriteError` for a failed write of ``path`` (which still holds its previous
    version, if it had one)."""
    kept = f"the previous {path.name} is kept" if path.exists() else "no earlier file existed"
    label = f"{what} {path}" if what else str(path)
    errnos = [e.errno for e in _error_chain(exc) if isinstance(e, OSError) and e.errno is not None]
    return (error or FileWriteError)(
        f"could not write {label}: {_reason(exc)}; {kept}",
        path=path,
        disk_full=is_disk_full(exc),
        errno_=errnos[0] if errnos else None,
    )


def _fsync_dir(folder: Path) -> None:
    """Make a rename durable (the directory entry), where the OS allows opening a directory."""
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_FILE_MODE = 0o666 & ~_umask()  # what open() would give a new file (mkstemp's default is 0600)


def temp_path_for(path: Path) -> Path:
    """A unique hidden temporary name next to ``path`` (same folder, so same filesystem)."""
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    os.chmod(name, _FILE_MODE)
    return Path(name)


def remove_stale_temp_files(folder: str | Path) -> list[Path]:
    """Remove the temporary files (:data:`TEMP_NAME`) that writes interrupted by a kill left in ``folder``.

    Only for a folder whose lock this process holds: nobody else writes there, so none of them is live.
    """
    removed = []
    folder = Path(folder)
    for temp in folder.glob(".*.tmp") if folder.is_dir() else []:
        if TEMP_NAME.match(temp.name) and temp.is_file():
            with contextlib.suppress(OSError):
                temp.unlink()
                removed.append(temp)
    return removed


@contextlib.contextmanager
def atomic_open(
    path: str | Path,
    what: str = "",
    before_commit: Callable[[], Any] | None = None,
    error: type[FileWriteError] | None = None,
) -> Iterator[BinaryIO]:
    """The one writer of moedrive: ``with atomic_open(path) as handle: handle.write(...)``.

    The body writes to a temporary file in ``path``'s own folder; when it ends, the file is flushed, fsynced
    and renamed over ``path`` (``before_commit`` runs just before the rename, e.g. to keep the previous
    version under another name). If anything fails -- the body, the fsync, the rename, a full disk (an
    ``OSError``, or torch's zip writer's ``RuntimeError``), a signal -- the temporary file is removed and
    ``path`` is left as it was. A write failure is raised as :class:`FileWriteError` (``error``), one line
    naming ``what`` and the file; any other exception (a bug, ``KeyboardInterrupt``) is re-raised unchanged.
    """
    path = Path(path)
    temp: Path | None = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        temp = temp_path_for(path)
        with open(temp, "wb") as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        if before_commit is not None:
            before_commit()
        os.replace(temp, path)
        temp = None
    except BaseException as exc:
        if temp is not None:
            with contextlib.suppress(OSError):
                temp.unlink()
        if isinstance(exc, FileWriteError) or not isinstance(exc, Exception) or not _is_write_failure(exc):
            raise
        raise write_failure(path, exc, what, error) from exc
    _fsync_dir(path.parent)


def atomic_write_bytes(path: str | Path, data: bytes, what: str = "") -> Path:
    """Write ``data`` to ``path`` atomically: the previous file stays intact if anything fails midway
    (:func:`atomic_open`; a failure raises :class:`FileWriteError`, one line naming the file)."""
    path = Path(path)
    with atomic_open(path, what) as handle:
        handle.write(data)
    return path


def atomic_write_text(path: str | Path, text: str, encoding: str = "utf-8", what: str = "") -> Path:
    """:func:`atomic_write_bytes` of ``text`` encoded."""
    return atomic_write_bytes(path, text.encode(encoding), what)


def strict_json_value(value: Any) -> Any:
    """``value`` with every non-finite float (and NaN/inf tensors or numpy scalars) replaced by ``None``."""
    if isinstance(value, dict):
        return {str(k): strict_json_value(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [strict_json_value(v) for v in value]
    if hasattr(value, "item") and callable(value.item) and getattr(value, "ndim", 0) == 0:
        value = value.item()  # a 0-d tensor or numpy scalar
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def dumps_strict(data: Any, indent: int | None = 2) -> str:
    """JSON text that any strict parser accepts (``null`` for a missing or non-finite figure)."""
    return json.dumps(strict_json_value(data), indent=indent, allow_nan=False)


def write_json(path: str | Path, data: Any, what: str = "") -> Path:
    """Strict JSON, written atomically (:func:`atomic_open`)."""
    return atomic_write_text(path, dumps_strict(data) + "\n", what=what)

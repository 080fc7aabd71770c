"""Run folders that survive crashes and refuse to be shared: atomic writes, a folder lock, attempt records.

* :func:`atomic_open` (the one writer; :func:`atomic_write_bytes` / :func:`atomic_write_text` / :func:`write_json`
  use it): write to a temporary file in the target's own folder, flush and fsync it, then ``os.replace`` it over
  the target. A failed write (a full disk...) removes the temporary file, keeps the previous file and raises
  :class:`FileWriteError`, one line naming the file. A reader (or a re-run after a
  crash, a full disk or ``kill -9``) sees either the previous complete file or the new complete file, never a
  truncated one. The temporary file lives in the same folder because a rename is only atomic within one
  filesystem (a temp folder on another filesystem would turn the rename into a copy).
* :func:`write_json` writes *strict* JSON: a NaN or infinite figure becomes ``null`` (bare ``NaN`` is not JSON).
* :class:`RunFolderLock`: an exclusive ``fcntl.flock`` on ``<run>/.lock`` (holding the PID and host) for the whole
  run. A second process on the same folder is refused with one line naming the PID holding the lock; a lock file
  left by a process that died (``kill -9``, a node crash) holds no flock any more and is taken over.
* :func:`begin_attempt` / :func:`end_attempt`: ``<run>/attempts.json`` lists every attempt on the folder (PID,
  host, start/end time, outcome), and :func:`archive_logs` moves an earlier attempt's ``logs/metrics.csv`` to
  ``logs/attempt-<N>/`` so a re-run never deletes it.
"""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
import re
import socket
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, BinaryIO

LOCK_NAME = ".lock"
ATTEMPTS_NAME = "attempts.json"


class RunError(RuntimeError):
    """A run that must end with a non-zero exit status and one line saying why (no traceback)."""

    exit_code = 1


class RunFolderLocked(RunError):
    """Another live process holds the run folder's lock."""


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


def commit_temp(temp: Path, path: Path) -> None:
    """fsync ``temp`` and rename it over ``path`` (atomic); removes ``temp`` and re-raises on failure."""
    try:
        with open(temp, "rb+") as handle:
            os.fsync(handle.fileno())
        os.replace(temp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            temp.unlink()
        raise
    _fsync_dir(path.parent)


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


# -- the folder lock --------------------------------------------------------------------------------------------
def process_rank() -> int:
    """This process's global rank from the launcher's environment (0 when not distributed).

    Lightning's DDP launcher re-runs the command line for ranks 1..N-1 in the same run folder: only rank 0
    takes the lock and writes the folder's records.
    """
    for name in ("RANK", "SLURM_PROCID", "LOCAL_RANK", "PMI_RANK", "OMPI_COMM_WORLD_RANK"):
        value = os.environ.get(name)
        if value is not None and value.strip().isdigit():
            return int(value)
    return 0


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` runs; a zombie (exited, not yet reaped by its parent) counts as dead."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as handle:
            return handle.read().rpartition(")")[2].split()[0] != "Z"
    except (OSError, IndexError):  # no /proc (not Linux): kill(0) said it exists
        return True


def read_lock(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text() or "{}")
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


class RunFolderLock:
    """Exclusive ownership of a run folder for the lifetime of one process (a context manager).

    ``fcntl.flock`` is released by the kernel when its holder dies, however it dies, so a lock left by ``kill -9``
    never blocks a re-run: the file still names the dead PID, which is reported as taken over. Where the
    filesystem has no flock (some network filesystems), the PID in the file decides: a live PID on this host
    refuses, a dead one is taken over.
    """

    def __init__(self, run_dir: str | Path) -> None:
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / LOCK_NAME
        self._fd: int | None = None
        self.previous: dict[str, Any] = {}
        self.took_over_stale = False

    def _refuse(self, holder: dict[str, Any]) -> RunFolderLocked:
        pid = holder.get("pid", "?")
        host = holder.get("host", "?")
        since = holder.get("since")
        when = f" since {since}" if since else ""
        return RunFolderLocked(
            f"run folder {self.run_dir} is in use by PID {pid} on {host}{when} (lock {self.path}); "
            f"wait for it to finish, stop it, or pick another folder (hydra.run.dir=...)"
        )

    def acquire(self) -> RunFolderLock:
        import fcntl

        self.run_dir.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        self.previous = read_lock(self.path)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise self._refuse(read_lock(self.path)) from None
        except OSError as exc:
            if exc.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL):
                os.close(fd)
                raise
            holder = self.previous
            same_host = holder.get("host") == socket.gethostname()
            if holder.get("pid") not in (None, os.getpid()) and (
                not same_host or pid_alive(int(holder["pid"]))
            ):
                os.close(fd)
                raise self._refuse(holder) from None
        self._fd = fd
        old_pid = self.previous.get("pid")
        self.took_over_stale = old_pid not in (None, os.getpid())
        record = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "since": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "argv": sys.argv,
        }
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(record) + "\n").encode(), 0)
        os.fsync(fd)
        return self

    def release(self) -> None:
        if self._fd is None:
            return
        import fcntl

        with contextlib.suppress(OSError):
            os.ftruncate(self._fd, 0)  # an empty lock file: nobody holds the folder
            fcntl.flock(self._fd, fcntl.LOCK_UN)
        os.close(self._fd)
        self._fd = None

    def __enter__(self) -> RunFolderLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


# -- attempts ---------------------------------------------------------------------------------------------------
def read_attempts(run_dir: str | Path) -> list[dict[str, Any]]:
    path = Path(run_dir) / ATTEMPTS_NAME
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return []
    return data if isinstance(data, list) else []


def begin_attempt(run_dir: str | Path, command: str, **details: Any) -> int:
    """Append a new attempt (number, PID, host, start time) to ``attempts.json``; returns its number (1-based).

    An earlier attempt still marked ``running`` ended without saying so (``kill -9``, a node failure): it is
    marked ``killed``.
    """
    run_dir = Path(run_dir)
    attempts = read_attempts(run_dir)
    for attempt in attempts:
        if attempt.get("outcome") == "running":
            attempt["outcome"] = "killed"
    number = len(attempts) + 1
    attempts.append(
        {
            "attempt": number,
            "command": command,
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "outcome": "running",
            **details,
        }
    )
    write_json(run_dir / ATTEMPTS_NAME, attempts)
    return number


def end_attempt(run_dir: str | Path, number: int, outcome: str, **details: Any) -> None:
    """Record how attempt ``number`` ended (``finished``, ``preempted``, ``interrupted``, ``diverged``,
    ``failed: disk full``, ``failed``)."""
    run_dir = Path(run_dir)
    attempts = read_attempts(run_dir)
    for attempt in attempts:
        if attempt.get("attempt") == number:
            attempt.update({"outcome": outcome, "ended": time.strftime("%Y-%m-%dT%H:%M:%S%z"), **details})
    write_json(run_dir / ATTEMPTS_NAME, attempts)


def archive_logs(run_dir: str | Path, logs: str = "logs") -> Path | None:
    """Move an earlier attempt's files in ``<run>/<logs>/`` (``metrics.csv``, ``hparams.yaml``) to
    ``<run>/<logs>/attempt-<N>/`` (N = 1, 2, ...), so the new attempt's logger starts a fresh file without
    deleting the old one. Returns the archive folder, or None when there was nothing to keep."""
    folder = Path(run_dir) / logs
    files = [p for p in (folder.iterdir() if folder.is_dir() else []) if p.is_file()]
    if not files:
        return None
    number = 1
    while (folder / f"attempt-{number}").exists():
        number += 1
    archive = folder / f"attempt-{number}"
    archive.mkdir()
    for path in files:
        os.replace(path, archive / path.name)
    return archive


_CURRENT: dict[str, Any] = {}


def note_attempt(**details: Any) -> None:
    """Add details (e.g. ``resumed_from``) to the running attempt's record in ``attempts.json``."""
    if "number" in _CURRENT:
        end_attempt(_CURRENT["run_dir"], _CURRENT["number"], "running", **details)


def mark_handed_over() -> None:
    """The running attempt saved its checkpoint and handed over to a scheduler's requeue (submitit exits)."""
    if "number" in _CURRENT:
        _CURRENT["handed_over"] = True


def outcome_of(exc: BaseException | None) -> str:
    """How an attempt ended, for ``attempts.json``: ``finished``, ``preempted`` (a scheduler's signal),
    ``interrupted`` (Ctrl-C), ``diverged``, ``failed: disk full`` or ``failed``."""
    if exc is None:
        return "finished"
    if isinstance(exc, SystemExit) and _CURRENT.get("handed_over"):
        return "preempted"
    if is_disk_full(exc):
        return "failed: disk full"
    names = [type(exc).__name__] + [base.__name__ for base in type(exc).__mro__]
    for name in names:
        outcome = {"Interrupted": "interrupted", "KeyboardInterrupt": "interrupted"}.get(name)
        outcome = outcome or {"Preempted": "preempted", "Diverged": "diverged"}.get(name)
        if outcome:
            return outcome
    return "failed"


def _record_end(run_dir: Path, number: int, outcome: str, **details: Any) -> None:
    """:func:`end_attempt`, which must not hide the error that ended the attempt when it cannot write either
    (the same full disk): then one line says that ``attempts.json`` could not record it."""
    try:
        end_attempt(run_dir, number, outcome, **details)
    except OSError as exc:
        print(f"[moedrive] {exc} (attempt {number} ended: {outcome})", file=sys.stderr, flush=True)


@contextlib.contextmanager
def run_guard(run_dir: str | Path, command: str, keep_logs: bool = True):
    """Own ``run_dir`` for one attempt: the folder lock, earlier logs archived, the attempt recorded.

    Temporary files that a killed earlier attempt left (``.metrics.json.*.tmp``, ``.last-prev.ckpt.*.tmp``...)
    are removed once the lock is held. Only the rank-0 process of a distributed run does any of this (the
    other ranks run in the same folder).
    """
    run_dir = Path(run_dir)
    if process_rank() != 0:
        yield None
        return
    lock = RunFolderLock(run_dir).acquire()
    try:
        if lock.took_over_stale:
            print(
                f"[moedrive] taking over the lock of {run_dir} from PID {lock.previous.get('pid')} "
                f"on {lock.previous.get('host')}, which is no longer running",
                file=sys.stderr,
            )
        for folder in (run_dir, run_dir / "checkpoints", run_dir / ".hydra"):
            remove_stale_temp_files(folder)
        if keep_logs:
            archive_logs(run_dir)
        number = begin_attempt(run_dir, command)
        _CURRENT.update(run_dir=run_dir, number=number)
        try:
            yield number
        except BaseException as exc:
            reason = str(exc).splitlines()[0][:300] if str(exc) else type(exc).__name__
            _record_end(run_dir, number, outcome_of(exc), error=reason)
            raise
        else:
            end_attempt(run_dir, number, "finished")
        finally:
            _CURRENT.clear()
    finally:
        lock.release()


def metrics_path(run_dir: str | Path, command: str) -> Path:
    """Where ``command`` writes its figures: ``metrics.json``, except that ``validate``/``test``/``predict``
    never overwrite a fit's: in a folder holding checkpoints, or whose ``metrics.json`` came from another
    command, they write ``metrics-<command>.json``."""
    run_dir = Path(run_dir)
    default = run_dir / "metrics.json"
    if command == "fit":
        return default
    other = False
    if default.exists():
        try:
            other = json.loads(default.read_text()).get("command", "fit") != command
        except (OSError, ValueError, AttributeError):
            other = True
    if other or (run_dir / "checkpoints").is_dir():
        return run_dir / f"metrics-{command}.json"
    return default

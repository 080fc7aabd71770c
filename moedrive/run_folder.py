"""A run folder's ownership: one process at a time, and a record of every attempt on it.

* :class:`RunFolderLock`: an exclusive ``fcntl.flock`` on ``<run>/.lock`` (holding the PID and host) for the whole
  run. A second process on the same folder is refused with one line naming the PID holding the lock; a lock file
  left by a process that died (``kill -9``, a node crash) holds no flock any more and is taken over.
* :func:`begin_attempt` / :func:`end_attempt`: ``<run>/attempts.json`` lists every attempt on the folder (PID,
  host, start/end time, outcome), and :func:`archive_logs` moves an earlier attempt's ``logs/metrics.csv`` to
  ``logs/attempt-<N>/`` so a re-run never deletes it.
* :func:`run_guard` does all of it for one attempt; :func:`metrics_path` says where a command writes its figures.

The files are written atomically (:mod:`moedrive.runs`).
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import socket
import sys
import time
from pathlib import Path
from typing import Any

from moedrive.runs import RunError, is_disk_full, remove_stale_temp_files, write_json

LOCK_NAME = ".lock"
ATTEMPTS_NAME = "attempts.json"


class RunFolderLocked(RunError):
    """Another live process holds the run folder's lock."""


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

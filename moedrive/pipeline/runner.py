"""Run a moedrive CLI verb in a subprocess, exactly the command a user would type: the one runner of the package.

The pipeline's stages (:mod:`moedrive.pipeline.stages`) and the tests use it; :func:`run` waits for the verb,
:func:`start` returns the running process (a test that signals it, a stage that watches it).
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any


def command(*args: str) -> list[str]:
    """The argv of ``moedrive <args>`` with this interpreter (the installed package, no PATH lookup)."""
    return [sys.executable, "-m", "moedrive.cli.main", *args]


def environment(threads: int | None = None, extra: Mapping[str, str] | None = None) -> dict[str, str]:
    """This process's environment with unbuffered output; ``threads`` sets ``OMP_NUM_THREADS``."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1", **(extra or {})}
    if threads is not None:
        env["OMP_NUM_THREADS"] = str(threads)
    return env


def run(
    *args: str,
    threads: int | None = None,
    env: Mapping[str, str] | None = None,
    cwd: str | Path | None = None,
    capture: bool = False,
    timeout: float | None = None,
    **popen: Any,
) -> subprocess.CompletedProcess:
    """Run ``moedrive <args>`` to its end; ``env`` adds to :func:`environment`; ``capture`` keeps stdout and
    stderr as text on the result."""
    if capture:
        popen.update(capture_output=True, text=True)
    return subprocess.run(command(*args), env=environment(threads, env), cwd=cwd, timeout=timeout, **popen)


def start(
    *args: str,
    threads: int | None = None,
    env: Mapping[str, str] | None = None,
    cwd: str | Path | None = None,
    **popen: Any,
) -> subprocess.Popen:
    """Start ``moedrive <args>`` and return the process (``popen`` as :class:`subprocess.Popen`'s)."""
    return subprocess.Popen(command(*args), env=environment(threads, env), cwd=cwd, **popen)


def shown(*args: str, threads: int | None = None) -> str:
    """The command line as a user would type it, for the log."""
    prefix = "" if threads is None else f"OMP_NUM_THREADS={threads} "
    return f"{prefix}moedrive {' '.join(args)}"

"""One ``python -m build`` per session (sdist, then the wheel from the sdist, as a release is made): the build's
own output is checked by test_build_clean.py, its wheel installed and read by test_wheel.py."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from moedrive.testing import once_per_run

ROOT = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class Build:
    result: subprocess.CompletedProcess
    out: Path

    @property
    def wheel(self) -> Path:
        return next(self.out.glob("moedrive-*.whl"))

    @property
    def sdist(self) -> Path:
        return next(self.out.glob("moedrive-*.tar.gz"))


@pytest.fixture(scope="session")
def build(tmp_path_factory) -> Build:
    """One build per test run, whichever worker needs it first (two at once would share the source tree)."""

    def produce(out: Path) -> None:
        # PYTHONDONTWRITEBYTECODE makes setuptools warn that it skips byte-compiling: a property of this shell
        env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
        result = subprocess.run(
            [sys.executable, "-m", "build", "--no-isolation", "-o", str(out), str(ROOT)],
            capture_output=True, text=True, env=env, timeout=600,
        )  # fmt: skip
        record = {"returncode": result.returncode, "stdout": result.stdout, "stderr": result.stderr}
        (out / "build.json").write_text(json.dumps(record))

    out = once_per_run(tmp_path_factory, "dist", produce)
    record = json.loads((out / "build.json").read_text())
    result = subprocess.CompletedProcess(["python", "-m", "build"], **record)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return Build(result, out)


@pytest.fixture(scope="session")
def wheel(build: Build) -> Path:
    return build.wheel

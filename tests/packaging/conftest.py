"""One ``python -m build`` per session (sdist, then the wheel from the sdist, as a release is made): the build's
own output is checked by test_build_clean.py, its wheel installed and read by test_wheel.py."""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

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
    out = tmp_path_factory.mktemp("dist")
    # PYTHONDONTWRITEBYTECODE makes setuptools warn that it skips byte-compiling: a property of this shell
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    result = subprocess.run(
        [sys.executable, "-m", "build", "--no-isolation", "-o", str(out), str(ROOT)],
        capture_output=True, text=True, env=env, timeout=600,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return Build(result, out)


@pytest.fixture(scope="session")
def wheel(build: Build) -> Path:
    return build.wheel

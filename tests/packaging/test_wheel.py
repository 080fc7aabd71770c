"""The built wheel is what a user installs: it must hold every module and config of the source tree, and
work from outside the checkout (editable installs hide a missing package)."""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
import venv
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _build(source: Path, out: Path) -> Path:
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(out), str(source)],
        check=True, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    built = sorted(out.glob("*.whl"), key=lambda p: p.stat().st_mtime)
    return built[-1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    return _build(ROOT, tmp_path_factory.mktemp("wheel"))


def _source_files() -> set[str]:
    tracked = subprocess.run(
        ["git", "ls-files", "moedrive", "conf"], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout.split()
    files = set()
    for name in tracked:
        if name.startswith("moedrive/") and (name.endswith(".py") or name.endswith(".txt")):
            files.add(name)
        elif name.startswith("conf/") and (name.endswith(".yaml") or name.endswith(".py")):
            files.add("moedrive/conf/" + name[len("conf/") :])
    return files


def test_wheel_holds_every_module_and_config(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    expected = _source_files()
    assert {"moedrive/sim/__init__.py", "moedrive/conf/config.yaml", "moedrive/cli/main.py"} <= expected
    missing = sorted(expected - names)
    assert not missing, f"the wheel lacks {len(missing)} file(s): {missing[:10]}"


def test_wheel_works_in_a_fresh_venv_from_outside_the_checkout(wheel, tmp_path):
    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=False)
    python = env_dir / "bin" / "python"
    site = Path(
        subprocess.run(
            [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
            capture_output=True, text=True, check=True,
        ).stdout.strip()
    )  # fmt: skip
    # reuse the dependencies installed here (torch, lightning, ...): a path entry, not a site dir, so the
    # editable moedrive's .pth finder of this environment is not activated in the new one
    (site / "_moedrive_test_deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    # the plugins under plugins/ are installed here in editable mode (their metadata is visible through the
    # path entry above); the new venv gets them as wheels, as a user would
    sources = sorted(p.parent for p in (ROOT / "plugins").glob("*/pyproject.toml"))
    plugins = [str(_build(source, tmp_path / source.name)) for source in sources]
    subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "-q", str(wheel), *plugins],
        check=True, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    moedrive = env_dir / "bin" / "moedrive"
    where = subprocess.run(
        [str(python), "-c", "import moedrive.sim, moedrive.conf; print(moedrive.sim.__file__)"],
        cwd=tmp_path, env=env, capture_output=True, text=True, check=True,
    ).stdout  # fmt: skip
    assert str(env_dir) in where and str(ROOT) not in where  # the wheel's copy, not the checkout's
    for args, expected in (
        (["--help"], "moedrive fit"),
        (["plugins", "list"], "random_routing"),
        (["sim", "record", "--help"], "--routes-per-type"),
    ):
        result = subprocess.run(
            [str(moedrive), *args], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300
        )
        assert result.returncode == 0, f"moedrive {' '.join(args)}: {result.stderr[-2000:]}"
        assert expected in result.stdout, result.stdout[-2000:]

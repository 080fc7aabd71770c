"""The built wheel (the session's ``python -m build``, tests/packaging/conftest.py) is what a user installs: it
must hold every module and config of the source tree, and work from outside the checkout (editable installs
hide a missing package)."""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
import venv
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _build(source: Path, out: Path) -> Path:
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(out), str(source)],
        check=True, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    built = sorted(out.glob("*.whl"), key=lambda p: p.stat().st_mtime)
    return built[-1]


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


def test_config_tree_ships_in_the_wheel_and_composes_from_it_alone(wheel, tmp_path):
    with zipfile.ZipFile(wheel) as archive:
        names = set(archive.namelist())
        archive.extractall(tmp_path / "site")
    for config in (
        "config.yaml",
        "experiment/geminus.yaml",
        "model/image_encoder/resnet34.yaml",
        "trainer/ddp_cpu.yaml",
    ):
        assert f"moedrive/conf/{config}" in names
    assert "moedrive/data/bench2drive_val_clips.txt" in names
    # Compose the config from the unpacked wheel alone, away from the checkout.
    probe = (
        "import moedrive, hydra; from moedrive.cli.config_groups import config_dir, register_parts_with_hydra;"
        "register_parts_with_hydra();"
        "hydra.initialize_config_module('moedrive.conf', version_base='1.3');"
        "cfg = hydra.compose('config', overrides=['experiment=scenario_moe']);"
        "print(moedrive.__file__, config_dir(), cfg.model.router.name)"
    )
    out = subprocess.run(
        [sys.executable, "-c", probe],
        cwd=tmp_path,
        env={"PYTHONPATH": str(tmp_path / "site"), "PATH": "/usr/bin:/bin"},
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    assert out[0].startswith(str(tmp_path / "site")) and out[1].startswith(str(tmp_path / "site"))
    assert out[2] == "scenario_aware"

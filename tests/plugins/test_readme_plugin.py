"""The README's "Write a plugin" example works as written: its own part name, a complete pyproject.toml.

The package is laid out from the README's code blocks and made importable the way ``pip install`` would (a
``dist-info`` with the entry points the pyproject declares, on ``PYTHONPATH``), then used through the CLI.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

import pytest

from moedrive.registry import REGISTRIES
from moedrive.testing import QUIET, read_metrics, run_moedrive

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    tomllib = pytest.importorskip("tomli")

README = Path(__file__).resolve().parents[2] / "README.md"


def _section() -> str:
    text = README.read_text()
    return text[text.index("## Write a plugin") : text.index("## Documentation")]


def _blocks(section: str, language: str) -> list[str]:
    return re.findall(rf"```{language}\n(.*?)```", section, flags=re.S)


@pytest.fixture
def readme_plugin(tmp_path, monkeypatch):
    section = _section()
    (code,) = _blocks(section, "python")
    (toml,) = _blocks(section, "toml")
    project = tomllib.loads(toml)
    assert project["build-system"]["build-backend"] == "setuptools.build_meta"
    (package,) = project["tool"]["setuptools"]["packages"]
    entry_points = project["project"]["entry-points"]["moedrive.plugins"]
    assert list(entry_points.values()) == [f"{package}.parts"]
    (tmp_path / package).mkdir()
    (tmp_path / package / "__init__.py").write_text("")
    (tmp_path / package / "parts.py").write_text(code)
    name, version = project["project"]["name"], project["project"]["version"]
    dist = tmp_path / f"{name.replace('-', '_')}-{version}.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n")
    lines = "".join(f"{k} = {v}\n" for k, v in entry_points.items())
    (dist / "entry_points.txt").write_text(f"[moedrive.plugins]\n{lines}")
    monkeypatch.setenv("PYTHONPATH", str(tmp_path))
    return name, re.search(r'register_router\("(\w+)"', code).group(1)


def test_readme_plugin_name_is_its_own():
    name = re.search(r'register_router\("(\w+)"', _section()).group(1)
    taken = {n for registry in REGISTRIES.values() for n in registry.list()}
    assert name not in taken  # not one the installed example / test plugins (or moedrive) register


def test_readme_plugin_installs_lists_and_trains(readme_plugin, tmp_path):
    dist_name, router = readme_plugin
    listing = run_moedrive("plugins", "list", "gate").stdout
    line = next(line for line in listing.splitlines() if f" {router} " in line)
    assert f"plugin {dist_name}" in line
    run_dir = tmp_path / "run"
    run_moedrive(
        "fit", "experiment=vanilla_moe", f"model/router={router}", "model.router.temperature=0.5", "data=synthetic",
        "data.dataset.num_samples={train:32,val:16,test:16}", "trainer.max_epochs=1", f"hydra.run.dir={run_dir}",
        *QUIET,
    )  # fmt: skip
    utilization = read_metrics(run_dir)["expert_utilization"]
    assert list(utilization) == [f"tempered_{i}" for i in range(4)]
    assert sum(utilization.values()) == pytest.approx(1.0)
    bad = run_moedrive("fit", f"model/router={router}", "model.router.temperature=hot", check=False)
    assert bad.returncode == 2 and "model.router.temperature" in bad.stderr.strip().splitlines()[-1]

"""``python -m build`` (sdist, then the wheel from the sdist) prints no warning and ships the licence."""

from __future__ import annotations

import tarfile
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_python_m_build_is_clean_and_ships_the_license(build):
    output = build.result.stdout + build.result.stderr
    warnings = [line for line in output.splitlines() if "warning" in line.lower()]
    assert not warnings, "\n".join(warnings[:10])
    wheel = build.wheel
    names = zipfile.ZipFile(wheel).namelist()
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names)
    metadata = next(n for n in names if n.endswith(".dist-info/METADATA"))
    text = zipfile.ZipFile(wheel).read(metadata).decode()
    assert "License-Expression: Apache-2.0" in text and "License-File: LICENSE" in text
    assert {n for n in names if n.startswith("moedrive/conf/") and n.endswith(".yaml")} == {
        "moedrive/conf/" + p.relative_to(ROOT / "conf").as_posix() for p in (ROOT / "conf").rglob("*.yaml")
    }
    with tarfile.open(build.sdist) as tar:
        assert any(n.endswith("/LICENSE") for n in tar.getnames())
    assert (ROOT / "LICENSE").read_text().lstrip().startswith("Apache License")

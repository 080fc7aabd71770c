"""Commands import only what they use: which heavy packages each light command imports is pinned here.

Each command runs in a fresh interpreter; at exit it reports the top-level packages among :data:`HEAVY` that are in
``sys.modules`` (and its peak resident memory, which ``moedrive bench``'s start-up suite reports against 150 MB).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from moedrive.data.bench2drive.generator import write_clip

HEAVY = ("torch", "torchvision", "lightning", "pytorch_lightning", "timm", "hydra", "torchmetrics")

PROBE = """
import json, sys
from moedrive.cli.main import main
rc = main(sys.argv[1:])
heavy = sorted({m.split('.')[0] for m in sys.modules} & set(json.loads(sys.stdin.readline())))
# VmHWM, not ru_maxrss: Linux carries the forking parent's high-water mark into ru_maxrss across exec
hwm = [line for line in open('/proc/self/status') if line.startswith('VmHWM')][0].split()[1]
print("PROBE" + json.dumps({"rc": rc, "heavy": heavy, "rss_mb": int(hwm) / 1024}))
"""


def probe(*argv: str) -> dict:
    result = subprocess.run(
        [sys.executable, "-c", PROBE, *argv],
        input=json.dumps(HEAVY) + "\n",
        capture_output=True,
        text=True,
        timeout=120,
    )
    lines = [line for line in result.stdout.splitlines() if line.startswith("PROBE")]
    assert lines, result.stderr[-2000:]
    return json.loads(lines[-1][5:])


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("lazy") / "root"
    write_clip(root, "Accident_Town01_Route1_Weather1", n_frames=30, image_size=(18, 32))
    return root


def test_help_imports_nothing_heavy() -> None:
    out = probe("--help")
    assert out["rc"] == 0 and out["heavy"] == [] and out["rss_mb"] < 150


def test_data_index_without_cache_imports_nothing_heavy(root: Path, tmp_path: Path) -> None:
    out = probe("data", "index", str(root), "--out", str(tmp_path / "i"), "--workers", "0", "--no-progress")
    assert out["rc"] == 0 and out["heavy"] == [] and out["rss_mb"] < 150
    assert (tmp_path / "i" / "bench2drive_index" / "meta.json").is_file()


def test_data_index_with_cache_stays_torch_free(root: Path, tmp_path: Path) -> None:
    argv = ["data", "index", str(root), "--out", str(tmp_path / "i"), "--cache", "--cache-dir", str(tmp_path)]
    out = probe(*argv, "--image-size", "16", "32", "--workers", "0", "--no-progress", "--measure", "2")
    assert out["rc"] == 0 and out["heavy"] == []


def test_b2d_score_imports_nothing_heavy(tmp_path: Path) -> None:
    from moedrive.evaluation.b2d_score import make_route_record

    results = tmp_path / "results.json"
    record = make_route_record("RouteScenario_1_rep0", "Accident_1", 100.0)
    results.write_text(json.dumps({"_checkpoint": {"records": [record]}}))
    out = probe("b2d-score", str(results))
    assert out["rc"] == 0 and out["heavy"] == [] and out["rss_mb"] < 150


def test_the_probe_sees_heavy_imports() -> None:
    """The probe itself works: a command that needs torch reports it."""
    out = probe("plugins", "list")
    assert out["rc"] == 0 and "torch" in out["heavy"]

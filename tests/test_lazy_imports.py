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
    from moedrive.evaluation.score import make_route_record

    results = tmp_path / "results.json"
    record = make_route_record("RouteScenario_1_rep0", "Accident_1", 100.0)
    results.write_text(json.dumps({"_checkpoint": {"records": [record]}}))
    out = probe("b2d-score", str(results))
    assert out["rc"] == 0 and out["heavy"] == [] and out["rss_mb"] < 150


def test_the_probe_sees_heavy_imports() -> None:
    """The probe itself works: a command that needs torch reports it (the installed test plugins import it)."""
    out = probe("plugins", "list")
    assert out["rc"] == 0 and "torch" in out["heavy"]


def _no_plugins_env() -> dict[str, str]:
    """The environment with every installed ``moedrive.plugins`` entry point disabled (they import torch)."""
    import importlib.metadata
    import os

    names = [ep.name for ep in importlib.metadata.entry_points(group="moedrive.plugins")]
    return {**os.environ, "MOEDRIVE_DISABLE_PLUGINS": ",".join(names)}


LIGHT = """
import contextlib, io, json, resource, sys, time
start = time.perf_counter()
from moedrive.cli.main import main
out, err = io.StringIO(), io.StringIO()
with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
    rc = main(sys.argv[1:])
seconds = time.perf_counter() - start
hwm = [line for line in open('/proc/self/status') if line.startswith('VmHWM')][0].split()[1]
print("PROBE" + json.dumps({"rc": rc, "torch": "torch" in sys.modules, "timm": "timm" in sys.modules,
      "rss_mb": int(hwm) / 1024, "seconds": seconds, "out": out.getvalue(), "err": err.getvalue()}))
"""


def light_probe(*argv: str, env: dict[str, str] | None = None) -> dict:
    result = subprocess.run(
        [sys.executable, "-c", LIGHT, *argv],
        capture_output=True,
        text=True,
        timeout=120,
        env=env or _no_plugins_env(),
    )
    lines = [line for line in result.stdout.splitlines() if line.startswith("PROBE")]
    assert lines, result.stderr[-2000:]
    return json.loads(lines[-1][5:])


def _listed_rows(text: str) -> list[tuple[str, ...]]:
    lines = text.split("\n\n")[0].splitlines()[1:]  # the table, without its header
    return [tuple(line.split()) for line in lines]


def test_plugins_list_is_torch_free_and_lists_every_built_in_part() -> None:
    """``moedrive plugins list [PATTERN]`` reads the declared parts (moedrive.parts): no torch, the same table as
    the registries give once every part's module is imported."""
    out = light_probe("plugins", "list")
    assert out["rc"] == 0 and not out["torch"] and not out["timm"] and out["rss_mb"] < 150, out
    rows = _listed_rows(out["out"])
    expected = {
        ("model/image_encoder", "timm", "built-in", "moedrive.models.encoders.TimmImageEncoder"),
        (
            "model/measurement_encoder",
            "tcp_measurement",
            "built-in",
            "moedrive.models.encoders.TCPMeasurementEncoder",
        ),
        ("model/router", "dual_aware", "built-in", "moedrive.models.routers.DualAwareRouter"),
        ("model/router", "scenario_aware", "built-in", "moedrive.models.routers.ScenarioAwareRouter"),
        ("model/router", "single", "built-in", "moedrive.models.routers.SingleRouter"),
        ("model/router", "topk", "built-in", "moedrive.models.routers.TopKRouter"),
        ("model/experts", "gru", "built-in", "moedrive.models.experts.gru.GRUExpertBank"),
        ("model/experts", "lora", "built-in", "moedrive.models.experts.lora.LoRAExpertBank"),
        ("data", "bench2drive", "built-in", "moedrive.data.bench2drive.dataset.Bench2DriveDataset"),
        ("data", "synthetic", "built-in", "moedrive.data.synthetic.SyntheticDrivingDataset"),
    }
    assert set(rows) == expected and len(rows) == 10
    assert "10 parts" in out["out"]
    # the declared classes are the ones the modules register, once imported
    from moedrive.registry import REGISTRIES

    for entries in REGISTRIES.values():
        for entry in entries.entries():
            if entry.plugin is None:
                assert (
                    f"{entry.cls.__module__}.{entry.cls.__qualname__}" == f"{entry.module}.{entry.qualname}"
                )
    routers = light_probe("plugins", "list", "rout")
    assert routers["rc"] == 0 and not routers["torch"]
    assert {r[1] for r in _listed_rows(routers["out"])} == {"dual_aware", "scenario_aware", "single", "topk"}


def test_fit_help_is_torch_free() -> None:
    out = light_probe("fit", "--help")
    assert out["rc"] == 0 and not out["torch"] and not out["timm"] and out["rss_mb"] < 150, out
    assert "model/router: dual_aware, scenario_aware, single, topk" in out["out"]
    assert "model/experts: gru, lora" in out["out"]


@pytest.mark.parametrize(
    ("override", "expected"),
    [
        ("model.router.tau=abc", "Value 'abc' of type 'str' could not be converted to Float"),
        ("experimentt=geminus", "Could not override 'experimentt'"),
        ("model/router=dual_awar", "Did you mean 'dual_aware'?"),
    ],
)
def test_config_errors_are_one_line_without_torch(override: str, expected: str) -> None:
    out = light_probe("fit", "experiment=geminus", "data=synthetic", override)
    assert out["rc"] == 2 and not out["torch"] and not out["timm"] and out["rss_mb"] < 150, out
    lines = out["err"].strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("moedrive: error:") and expected in lines[0], lines


def test_shell_completion_is_torch_free() -> None:
    env = {**_no_plugins_env(), "COMP_LINE": "moedrive fit model/router=d", "COMP_POINT": "27"}
    out = light_probe("fit", "-sc", "query=bash", env=env)
    assert out["rc"] == 0 and not out["torch"] and not out["timm"] and out["rss_mb"] < 150, out
    assert "model/router=dual_aware" in out["out"].split()

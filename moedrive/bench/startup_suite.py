"""Start-up cost of the light commands: peak resident memory and whether torch (or another heavy package) loads.

Each command runs in a fresh interpreter through :func:`moedrive.cli.main.main`; at exit the child reports the
heavy top-level packages in ``sys.modules`` and its ``VmHWM`` (peak resident set, from ``/proc/self/status``).
Not ``ru_maxrss``: Linux carries the forking parent's high-water mark into the child's ``ru_maxrss`` across
``exec``, so a child started from a process that has torch loaded would report the parent's 600+ MB.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from moedrive.bench.rows import Log, Row, Settings

HEAVY = ("torch", "torchvision", "lightning", "pytorch_lightning", "timm", "hydra", "torchmetrics")
RSS_LIMIT_MB = 150.0

_PROBE = """
import json, sys
from moedrive.cli.main import main
rc = main(sys.argv[1:])
heavy = sorted({m.split('.')[0] for m in sys.modules} & set(json.loads(sys.stdin.readline())))
hwm = None
try:
    with open('/proc/self/status') as f:
        hwm = int([line for line in f if line.startswith('VmHWM')][0].split()[1]) / 1024
except (OSError, IndexError):
    import resource
    hwm = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print("PROBE" + json.dumps({"rc": rc, "heavy": heavy, "rss_mb": hwm}))
"""


def probe_command(argv: Sequence[str], timeout: float = 300.0) -> dict[str, Any]:
    """Run ``moedrive <argv>`` in a fresh interpreter: exit status, heavy packages imported, peak RSS (MB)."""
    start = time.perf_counter()
    result = subprocess.run(
        [sys.executable, "-c", _PROBE, *argv],
        input=json.dumps(HEAVY) + "\n",
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    lines = [line for line in result.stdout.splitlines() if line.startswith("PROBE")]
    if not lines:
        raise RuntimeError(f"moedrive {' '.join(argv)} gave no probe line: {result.stderr[-1500:]}")
    out = json.loads(lines[-1][len("PROBE") :])
    out["seconds"] = time.perf_counter() - start
    return out


def startup_commands(workdir: Path) -> dict[str, list[str]]:
    """The probed commands, with the small inputs they need written under ``workdir``."""
    from moedrive.data.bench2drive.generator import write_clip
    from moedrive.evaluation.score import make_route_record

    root = workdir / "root"
    write_clip(root, "Accident_Town01_Route1_Weather1", n_frames=40, image_size=(90, 160))
    results = workdir / "results.json"
    records = [make_route_record(f"RouteScenario_{k}_rep0", "Accident_1", 100.0 - k) for k in range(3)]
    results.write_text(json.dumps({"_checkpoint": {"records": records}}))
    return {
        "--help": ["--help"],
        "data index": [
            "data",
            "index",
            str(root),
            "--out",
            str(workdir / "index"),
            "--workers",
            "0",
            "--no-progress",
        ],
        "b2d-score": ["b2d-score", str(results)],
    }


def startup_suite(settings: Settings, log: Log) -> list[Row]:
    """Rows: each light command's peak RSS against the 150 MB limit, and how many of them imported torch."""
    rows, probes = [], {}
    with tempfile.TemporaryDirectory(prefix="moedrive-startup-") as tmp:
        for case, argv in startup_commands(Path(tmp)).items():
            probe = probe_command(argv)
            if probe["rc"] != 0:
                raise RuntimeError(f"moedrive {' '.join(argv)} exited {probe['rc']}")
            probes[case] = probe
            heavy = ",".join(probe["heavy"]) or "none"
            log(f"  startup {case}: {probe['rss_mb']:.0f} MB peak RSS, heavy imports: {heavy}")
            rows.append(
                Row(
                    "startup",
                    "fresh process",
                    None,
                    case,
                    "limit",
                    probe["rss_mb"],
                    RSS_LIMIT_MB,
                    "MB peak RSS",
                    probe["rss_mb"] / RSS_LIMIT_MB,
                    None,
                    f"torch imported: {'yes' if 'torch' in probe['heavy'] else 'no'}; heavy: {heavy}; "
                    f"{probe['seconds']:.1f} s",
                )
            )
    worst = max(p["rss_mb"] for p in probes.values())
    rows.append(
        Row(
            "startup",
            "fresh process",
            None,
            "max",
            "limit",
            worst,
            RSS_LIMIT_MB,
            "MB peak RSS",
            worst / RSS_LIMIT_MB,
        )
    )
    with_torch = [c for c, p in probes.items() if "torch" in p["heavy"]]
    rows.append(
        Row(
            "startup",
            "fresh process",
            None,
            "torch imported",
            "none",
            float(len(with_torch)),
            0.0,
            "commands",
            float(len(with_torch)),
            None,
            ", ".join(with_torch) or f"none of {', '.join(probes)}",
        )
    )
    return rows

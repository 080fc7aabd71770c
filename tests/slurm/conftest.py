"""A one-node SLURM cluster for the ``slurm`` tests, started once per session by scripts/slurm_cluster.sh.

The daemons (munged, slurmctld, slurmd) run from a temp folder with their own munge key, socket, state and
logs; ``SLURM_CONF`` points at its slurm.conf while the tests run. Afterwards they are stopped by their pids
and the fixture asserts that they are gone. Without the binaries (``apt-get install -y slurm-wlm munge``) or
root, every test here is skipped with a one-line reason.
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "slurm_cluster.sh"
BINARIES = ("munged", "mungekey", "slurmctld", "slurmd", "sbatch", "squeue", "scancel", "srun")


@dataclass(frozen=True)
class Cluster:
    root: Path
    conf: Path

    def pids(self) -> dict[str, int]:
        files = {
            "slurmd": self.root / "slurmd.pid",
            "slurmctld": self.root / "slurmctld.pid",
            "munged": self.root / "munge" / "munged.pid",
        }
        return {name: int(f.read_text().strip()) for name, f in files.items() if f.is_file()}

    def squeue(self, *args: str) -> str:
        return subprocess.run(
            ["squeue", "-h", *args], capture_output=True, text=True, check=True, env=os.environ
        ).stdout

    def wait_until_empty(self, timeout_s: float = 120) -> None:
        end = time.monotonic() + timeout_s
        while self.squeue().strip():
            if time.monotonic() > end:
                raise AssertionError(f"jobs still queued after {timeout_s} s:\n{self.squeue()}")
            time.sleep(0.5)


def flat(node: dict, prefix: str = "") -> dict:
    """``{"l2": {"0.5": x}}`` -> ``{"l2.0.5": x}``: figures in one level, for ``pytest.approx(..., nan_ok=True)``
    (a figure that does not apply, None, becomes NaN)."""
    out = {}
    for key, value in node.items():
        name = f"{prefix}{key}"
        out.update(
            flat(value, name + ".")
            if isinstance(value, dict)
            else {name: math.nan if value is None else value}
        )
    return out


@pytest.fixture(name="flat", scope="session")
def flat_fixture():
    return flat


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def missing_reason() -> str | None:
    missing = [b for b in BINARIES if shutil.which(b) is None]
    if missing:
        return f"SLURM binaries absent ({', '.join(missing)}): apt-get install -y slurm-wlm munge"
    if os.geteuid() != 0:
        return "the one-node SLURM cluster runs as root (SlurmUser=root)"
    return None


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    reason = missing_reason()
    here = Path(__file__).parent
    for item in items:
        if Path(str(item.fspath)).is_relative_to(here):
            item.add_marker(pytest.mark.slurm)
            if reason:
                item.add_marker(pytest.mark.skip(reason=reason))


@pytest.fixture(scope="session")
def slurm_cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Cluster]:
    # a short path: munge's and slurm's socket paths are limited to ~100 characters
    root = Path(tmp_path_factory.mktemp("slurm", numbered=True))
    started = subprocess.run(["bash", str(SCRIPT), "start", str(root)], capture_output=True, text=True)
    cluster = Cluster(root, root / "slurm.conf")
    previous = os.environ.get("SLURM_CONF")
    try:
        assert started.returncode == 0, f"cluster did not start:\n{started.stdout}\n{started.stderr}"
        os.environ["SLURM_CONF"] = str(cluster.conf)
        yield cluster
    finally:
        pids = cluster.pids()
        subprocess.run(["bash", str(SCRIPT), "stop", str(root)], check=False)
        if previous is None:
            os.environ.pop("SLURM_CONF", None)
        else:
            os.environ["SLURM_CONF"] = previous
        assert set(pids) == {"slurmd", "slurmctld", "munged"}, pids
        alive = {name: pid for name, pid in pids.items() if _alive(pid)}
        assert not alive, f"daemons still running after stop: {alive}"

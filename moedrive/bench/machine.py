"""What a benchmark ran on: CPU, cores, torch build and threads, and how loaded the machine was."""

from __future__ import annotations

import os
import platform
import sys
from typing import Any

import torch


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def load_average() -> list[float] | None:
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except (AttributeError, OSError):
        return None


def describe_machine() -> dict[str, Any]:
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count() or 1
    cuda = torch.cuda.is_available()
    return {
        "cpu": cpu_model(),
        "logical_cores": os.cpu_count(),
        "usable_cores": usable,
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "torch_interop_threads": torch.get_num_interop_threads(),
        "mkldnn": bool(torch.backends.mkldnn.is_available()),
        "cuda": torch.cuda.get_device_name(0) if cuda else None,
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "load_average_start": load_average(),
    }


def under_load(load: list[float] | None, cores: int | None) -> bool:
    """True when the 1-minute load average exceeds half the cores: other work competed for the CPU."""
    if not load or not cores:
        return False
    return load[0] > 0.5 * cores


def machine_line(machine: dict[str, Any]) -> str:
    load = machine.get("load_average_start")
    parts = [
        f"{machine['cpu']}",
        f"{machine['usable_cores']}/{machine['logical_cores']} cores",
        f"torch {machine['torch']}",
        f"{machine['torch_threads']} threads",
    ]
    if machine.get("cuda"):
        parts.append(machine["cuda"])
    if load:
        parts.append(f"load avg {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} at start")
    if machine.get("load_average_end"):
        end = machine["load_average_end"]
        parts.append(f"{end[0]:.2f} {end[1]:.2f} {end[2]:.2f} at end")
    return ", ".join(parts)

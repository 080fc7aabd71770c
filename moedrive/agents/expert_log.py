"""Per-step log of which expert drove: one JSONL (or CSV) row per agent step, plus a usage summary.

Columns: ``step``, ``timestamp``, ``expert``, ``expert_index``, ``uncertainty`` (normalised router entropy; empty
without a router), ``throttle``, ``steer``, ``brake``, ``speed`` (m/s), ``command`` (CARLA RoadOption int),
``target_x``, ``target_y`` (ego frame, m), ``desired_speed`` (m/s, from the PID) and ``used_target`` (the PID aimed
at the route target point instead of the predicted waypoints). A step without a model call (the agent's
zero-control first step) has ``expert`` None and ``expert_index`` -1 and is not counted in ``expert_steps``.
"""

from __future__ import annotations

import csv
import json
import math
from collections import Counter
from pathlib import Path
from typing import Any, TextIO

COLUMNS: tuple[str, ...] = (
    "step", "timestamp", "expert", "expert_index", "uncertainty", "throttle", "steer", "brake", "speed", "command",
    "target_x", "target_y", "desired_speed", "used_target",
)  # fmt: skip
FORMATS = ("jsonl", "csv")


class ExpertLog:
    """Writes ``<folder>/<name>.<jsonl|csv>`` row by row (flushed each step) and ``<name>.summary.json`` on
    :meth:`close`."""

    def __init__(self, folder: str | Path, name: str, fmt: str = "jsonl") -> None:
        if fmt not in FORMATS:
            raise ValueError(f"expert log format must be one of {', '.join(FORMATS)}, got {fmt!r}")
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.format = fmt
        self.path = self.folder / f"{name}.{fmt}"
        self.summary_path = self.folder / f"{name}.summary.json"
        self._file: TextIO | None = open(self.path, "w", encoding="utf-8", newline="")  # noqa: SIM115
        self._csv = csv.DictWriter(self._file, fieldnames=COLUMNS) if fmt == "csv" else None
        if self._csv is not None:
            self._csv.writeheader()
        self.usage: Counter[str] = Counter()
        self.steps = 0
        self._uncertainty_sum = 0.0
        self._uncertainty_n = 0

    def write(self, row: dict[str, Any]) -> None:
        if self._file is None:
            raise RuntimeError(f"expert log {self.path} is closed")
        missing = [c for c in COLUMNS if c not in row]
        if missing:
            raise ValueError(f"expert log row lacks {missing}")
        clean = {c: row[c] for c in COLUMNS}
        if self._csv is not None:
            self._csv.writerow({k: ("" if v is None else v) for k, v in clean.items()})
        else:
            self._file.write(json.dumps(clean) + "\n")
        self._file.flush()
        if row["expert"] is not None:  # None: no model call this step (the agent's zero-control first step)
            self.usage[str(row["expert"])] += 1
        self.steps += 1
        u = row["uncertainty"]
        if u is not None and math.isfinite(float(u)):
            self._uncertainty_sum += float(u)
            self._uncertainty_n += 1

    def summary(self) -> dict[str, Any]:
        planned = sum(self.usage.values())
        return {
            "steps": self.steps,
            "expert_steps": dict(self.usage),
            "expert_share": {k: v / planned for k, v in self.usage.items()} if planned else {},
            "mean_uncertainty": self._uncertainty_sum / self._uncertainty_n if self._uncertainty_n else None,
            "log": self.path.name,
        }

    def close(self) -> None:
        if self._file is None:
            return
        self._file.close()
        self._file = None
        self.summary_path.write_text(json.dumps(self.summary(), indent=2) + "\n", encoding="utf-8")

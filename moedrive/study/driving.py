"""The study's closed-loop tasks: one chunk per (model, scenario type), for the held-out and the calibration
routes alike (:func:`chunk_tasks`, driven by :func:`moedrive.pipeline.stages.drive`)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from moedrive.pipeline import stages
from moedrive.study.training import RUNTIME


def chunk_tasks(
    models: Sequence[dict[str, Any]], routes: Sequence[Any], loop_dir: Path, drive_batch: int
) -> tuple[list[dict[str, Any]], dict[str, list]]:
    """(tasks, {model label: its routes}): a task per model and scenario type of ``routes`` (a model with
    ``types`` drives only those), its results file ``<loop_dir>/<label>/<SimType>.json``; planners in lock-step
    batches of ``drive_batch`` with the study's runtime options (:data:`moedrive.study.training.RUNTIME`), the
    reference policies route by route."""
    by_type: dict[str, list[dict[str, Any]]] = {}
    for r, as_dict in zip(routes, stages.route_dicts(routes)):
        by_type.setdefault(r.sim_type, []).append(as_dict)
    tasks = []
    for model in models:
        for sim_type, chunk in by_type.items():
            if sim_type not in model.get("types", by_type):
                continue
            tasks.append(
                {
                    **model,
                    "key": (model["label"], sim_type),
                    "routes": chunk,
                    "out_json": str(loop_dir / model["label"] / f"{sim_type}.json"),
                    **(
                        {"batch": drive_batch, "runtime": dict(RUNTIME)}
                        if model["kind"] == "planner"
                        else {"batch": 1}
                    ),
                }
            )
    model_routes = {m["label"]: [r for r in routes if r.sim_type in m.get("types", by_type)] for m in models}
    return tasks, model_routes

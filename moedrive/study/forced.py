"""The study's forced-expert rows and the closed-loop half of the expert x subset matrix (issue 22).

A scenario-routed model that loses a scenario type may lose it to its routing (frames sent to the wrong
expert), to a starved scene expert, or to a weak Global Expert. The study drives such models again over the
same held-out routes with the router replaced:

- ``scene``: every frame of a route through the expert of its scenario type's subset (the scenario label as an
  oracle router, :class:`moedrive.sim.policies.SceneForcedPolicy`);
- ``global``: every frame through the Global Expert (GEMINUS).

Beside the routed model and SingleExpert on the same seeds and routes, per scenario type:

- routed < scene forced: the routing loses it (frames reach the wrong expert);
- scene forced < SingleExpert: the scene expert is starved or the partition cut what it needed from other subsets;
- global forced < SingleExpert: training beside the router cost the Global Expert (shared encoder).

Only the first seeds (``--forced-seeds``) are driven: these rows explain, the intervals of the main table judge.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from moedrive.evaluation.score import closed_loop_score
from moedrive.study.stats import model_label
from moedrive.subsets import SUBSETS, embedded_subset

FORCED = ("scene", "global")
"""The forced rows: each route's scene expert, the Global Expert."""


def forced_label(variant: str, seed: int, forced: str) -> str:
    """The key of a forced model in the study's results: ``geminus,seed=0,forced=scene``."""
    return f"{model_label(variant, seed)},forced={forced}"


def forced_kinds(experts: Sequence[str]) -> list[str]:
    """Which forced rows a model with these experts gets: ``scene`` when it has an expert per subset, and then
    ``global`` when it also has a Global Expert (SingleExpert and VanillaMoE get none)."""
    if not all(name in experts for name in SUBSETS):
        return []
    return ["scene", "global"] if "global" in experts else ["scene"]


def forced_models(
    runs: Mapping[tuple[str, int], Any],
    open_loop: Mapping[tuple[str, int], Mapping[str, Any]],
    seeds: Sequence[int],
) -> list[dict[str, Any]]:
    """The closed-loop models of the forced rows (``label``, ``kind``, ``ckpt``, ``force_expert``): each trained
    model of ``seeds`` whose experts (its metrics.json's ``expert_utilization``) allow it."""
    models = []
    for (variant, seed), folder in runs.items():
        if seed not in seeds:
            continue
        experts = list(open_loop[(variant, seed)].get("expert_utilization") or {})
        for forced in forced_kinds(experts):
            models.append(
                {
                    "label": forced_label(variant, seed, forced),
                    "kind": "planner",
                    "ckpt": str(folder / "checkpoints" / "last.ckpt"),
                    "force_expert": forced,
                }
            )
    return models


def success_by_type(records: Sequence[Mapping[str, Any]]) -> dict[str, float]:
    success = np.array(closed_loop_score(records, None, "embedded")["route_shares"]["success"], dtype=float)
    types = np.array([r["scenario_name"] for r in records])
    return {name: float(success[types == name].mean()) for name in sorted(set(types))}


def forced_rows(
    records: Mapping[str, Sequence[Mapping[str, Any]]],
    scenario_types: Mapping[str, Mapping[str, Mapping[str, Any]]],
    seeds: Sequence[int],
    l2_per_subset: Mapping[str, Any] | None = None,
) -> tuple[dict[str, Any] | None, dict[str, Any] | None]:
    """(``forced``, ``expert_matrix``) of report.json; ``forced`` is None when no forced model was driven.

    ``forced[variant][scenario type]``: success (%) per seed of ``routed``, each forced row and, when studied,
    ``single_expert``, with their means; ``expert_matrix``: per variant, the closed-loop success per subset of
    each row (``scene`` is its subset's own expert), beside ``l2_per_subset`` (the open-loop half, GEMINUS).
    The routed and SingleExpert columns are the report's ``scenario_types`` rows (``seeds`` their order)."""
    variants = list(scenario_types)
    rows: dict[str, dict[str, dict[str, Any]]] = {}
    matrix: dict[str, dict[str, dict[str, float]]] = {}
    open_loop_l2 = None if l2_per_subset is None else l2_per_subset.get("mean")
    forced_seeds = [
        s for s in seeds if any(forced_label(v, s, f) in records for v in variants for f in FORCED)
    ]
    if not forced_seeds:
        no_rows = {"seeds": [], "closed_loop_success": {}, "open_loop_l2": open_loop_l2}
        return None, (no_rows if open_loop_l2 is not None else None)
    at = [list(seeds).index(s) for s in forced_seeds]

    def studied(variant: str) -> list[dict[str, float]]:
        return [
            {t: row["success_rate_per_seed"][i] for t, row in scenario_types[variant].items()} for i in at
        ]

    compare = ["single_expert"] if "single_expert" in variants else []
    for variant in variants:
        kinds = [f for f in FORCED if all(forced_label(variant, s, f) in records for s in forced_seeds)]
        if not kinds:
            continue
        columns: dict[str, list[dict[str, float]]] = {
            "routed": studied(variant),
            **{
                f: [success_by_type(records[forced_label(variant, s, f)]) for s in forced_seeds]
                for f in kinds
            },
            **{c: studied(c) for c in compare},
        }
        types = sorted(columns["routed"][0])
        rows[variant] = {
            name: {
                column: {
                    "mean": float(np.mean([seed[name] for seed in per_seed])),
                    "per_seed": [seed[name] for seed in per_seed],
                }
                for column, per_seed in columns.items()
            }
            for name in types
        }
        matrix[variant] = {
            column: {
                subset: float(
                    np.mean([rows[variant][t][column]["mean"] for t in types if embedded_subset(t) == subset])
                )
                for subset in SUBSETS
                if any(embedded_subset(t) == subset for t in types)
            }
            for column in columns
        }
    forced = {"seeds": forced_seeds, "rows": rows}
    expert_matrix = {
        "seeds": forced_seeds,
        "closed_loop_success": matrix,
        "open_loop_l2": open_loop_l2,
    }
    return forced, expert_matrix


COLUMN_TITLES = {
    "routed": "routed",
    "scene": "scene expert forced",
    "global": "Global Expert forced",
    "single_expert": "SingleExpert",
}


def forced_lines(report: Mapping[str, Any]) -> list[str]:
    """report.md's section of the forced rows and the closed-loop expert x subset matrix."""
    forced, matrix = report.get("forced"), report.get("expert_matrix")
    if not forced:
        return []
    seeds = ", ".join(map(str, forced["seeds"]))
    lines = [
        "## Routing, scene experts, Global Expert: the forced rows (closed loop, success %)",
        "",
        f"Seeds {seeds}, the same held-out routes; each seed's value in brackets. Routed below scene-forced: the "
        "routing loses the type. Scene-forced below SingleExpert: the scene expert is starved (or the partition "
        "cut what it learns from other subsets). Global-forced below SingleExpert: training beside the router "
        "cost the Global Expert. These rows explain; the intervals of the main table judge.",
        "",
    ]
    for variant, types in forced["rows"].items():
        columns = list(next(iter(types.values())))
        lines += [
            f"**{variant}**",
            "",
            "| scenario type | " + " | ".join(COLUMN_TITLES.get(c, c) for c in columns) + " |",
            "|---|" + "---:|" * len(columns),
        ]
        for name, cells in types.items():
            values = [
                f"{cells[c]['mean']:.0f} ({'/'.join(f'{x:.0f}' for x in cells[c]['per_seed'])})"
                for c in columns
            ]
            lines.append(f"| {name} | " + " | ".join(values) + " |")
        lines.append("")
    if matrix:
        lines += ["Per subset (mean over its scenario types and the seeds):", ""]
        for variant, columns in matrix["closed_loop_success"].items():
            subsets = list(next(iter(columns.values())))
            lines += [
                f"| {variant} | " + " | ".join(subsets) + " |",
                "|---|" + "---:|" * len(subsets),
                *[
                    f"| {COLUMN_TITLES.get(c, c)} | " + " | ".join(f"{row[s]:.0f}" for s in subsets) + " |"
                    for c, row in columns.items()
                ],
                "",
            ]
    return lines

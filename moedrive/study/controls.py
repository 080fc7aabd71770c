"""The study's one-subset control (``--subset-controls``): SingleExpert trained on one subset's clips only.

A scene expert of ScenarioMoE or GEMINUS learns from its subset's frames alone. Where it loses a scenario type
that SingleExpert wins, the forced rows (:mod:`moedrive.study.forced`) cannot tell a starved expert from a
partition that cuts what the type needs from other subsets (the issue-22 probe: a SingleExpert trained on the
merging clips alone drove 0/10 on-ramp routes; adding the overtaking clips brought it to 8/10). The control is
that question asked directly: SingleExpert (the same network, the variant's chosen budget) trained with
``data.dataset.subsets=[<subset>]`` -- every recorded frame of the subset's clips, up to the sample cap -- for the
seeds of ``--forced-seeds``, driven over the held-out routes of the subset's scenario types.

- control below SingleExpert: the type needs what other subsets teach (the partition costs it);
- control at SingleExpert, scene expert forced below both: the scene expert is starved (its share of the
  sample cap, or the router's loss on the shared encoder), not the partition.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from moedrive.study.stats import model_label
from moedrive.subsets import SUBSETS, embedded_subset

CONTROL = "single_expert"
"""The variant trained on one subset (its budget is the study's SingleExpert budget)."""


def control_label(seed: int, subset: str) -> str:
    """The key of a control model in the study's results: ``single_expert,seed=0,subset=merging``."""
    return f"{model_label(CONTROL, seed)},subset={subset}"


def parse_controls(text: str) -> list[str]:
    """``"merging,give_way"`` -> the subset names (each once, known)."""
    names = [x.strip() for x in text.split(",") if x.strip()]
    bad = [x for x in names if x not in SUBSETS]
    if bad or len(set(names)) != len(names):
        raise ValueError(f"--subset-controls {text!r}: subset names, each once, from {', '.join(SUBSETS)}")
    return names


def subset_types(subset: str, sim_types: Sequence[str]) -> list[str]:
    """The scenario types of the suite whose subset (scene expert) is ``subset``."""
    return [t for t in sim_types if embedded_subset(t) == subset]


def train_controls(
    args: argparse.Namespace,
    data_dir: Path,
    out: Path,
    epochs: int,
    train: Callable[..., dict[tuple[str, int], Path]],
) -> dict[tuple[str, int], Path]:
    """``{(subset, seed): fit}``: SingleExpert on each ``--subset-controls`` subset, seeds ``--forced-seeds``, in
    ``<out>/controls/<subset>/e<epochs>`` (one sweep folder per subset: the fits differ only in the data)."""
    fits: dict[tuple[str, int], Path] = {}
    for subset in args.subset_control_list:
        sub = argparse.Namespace(**vars(args))
        sub.fit_override = [*args.fit_override, f"data.dataset.subsets=[{subset}]"]
        print(f"[study] control: SingleExpert on the {subset} clips only, {epochs} epochs", flush=True)
        found = train(
            sub, data_dir, out / "controls" / subset / f"e{epochs}", [CONTROL], args.forced_seed_list, epochs
        )
        fits.update({(subset, seed): folder for (_, seed), folder in found.items()})
    return fits


def control_models(fits: Mapping[tuple[str, int], Path], sim_types: Sequence[str]) -> list[dict[str, Any]]:
    """The closed-loop models of the controls: each drives only its subset's scenario types (``types``)."""
    return [
        {
            "label": control_label(seed, subset),
            "kind": "planner",
            "ckpt": str(folder / "checkpoints" / "last.ckpt"),
            "types": subset_types(subset, sim_types),
        }
        for (subset, seed), folder in fits.items()
    ]


def control_rows(
    records: Mapping[str, Sequence[Mapping[str, Any]]],
    scenario_types: Mapping[str, Mapping[str, Mapping[str, Any]]],
    seeds: Sequence[int],
    subsets: Sequence[str],
) -> dict[str, Any] | None:
    """report.json's ``subset_controls``: per subset and scenario type, the control's and SingleExpert's success
    (%) per control seed (the ``seeds`` whose controls were driven) with their means (SingleExpert's from the
    report's ``scenario_types``)."""
    from moedrive.study.forced import success_by_type

    control_seeds = [s for s in seeds if all(control_label(s, x) in records for x in subsets)]
    if not subsets or CONTROL not in scenario_types or not control_seeds:
        return None
    at = [list(seeds).index(s) for s in control_seeds]
    rows: dict[str, dict[str, Any]] = {}
    for subset in subsets:
        per_seed = [success_by_type(records[control_label(s, subset)]) for s in control_seeds]
        rows[subset] = {}
        for name in sorted(per_seed[0]):
            full = [scenario_types[CONTROL][name]["success_rate_per_seed"][i] for i in at]
            alone = [p[name] for p in per_seed]
            rows[subset][name] = {
                "one_subset": {"mean": float(np.mean(alone)), "per_seed": alone},
                "single_expert": {"mean": float(np.mean(full)), "per_seed": full},
            }
    return {"seeds": control_seeds, "rows": rows}


def control_means(controls: Mapping[str, Any]) -> dict[str, float]:
    """``expert_matrix.one_subset_single_expert``: each control's mean success over its subset's types."""
    return {
        subset: float(np.mean([cell["one_subset"]["mean"] for cell in types.values()]))
        for subset, types in controls["rows"].items()
    }


def control_lines(controls: Mapping[str, Any] | None) -> list[str]:
    """report.md's section of the one-subset controls."""
    if not controls:
        return []
    lines = [
        "## SingleExpert trained on one subset (closed loop, success %)",
        "",
        f"Seeds {', '.join(map(str, controls['seeds']))}; each seed's value in brackets. Below SingleExpert: the "
        "type needs what the other subsets' clips teach, so a hard partition costs it.",
        "",
        "| subset | scenario type | SingleExpert, every clip | SingleExpert, this subset's clips only |",
        "|---|---|---:|---:|",
    ]
    for subset, types in controls["rows"].items():
        for name, cells in types.items():
            values = [
                f"{cells[c]['mean']:.0f} ({'/'.join(f'{x:.0f}' for x in cells[c]['per_seed'])})"
                for c in ("single_expert", "one_subset")
            ]
            lines.append(f"| {subset} | {name} | {' | '.join(values)} |")
    return [*lines, ""]

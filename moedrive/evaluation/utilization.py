"""Closed-loop expert utilisation: which expert drove each policy step, per ability (Table V, closed loop)."""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping, Sequence
from typing import Any

from moedrive.subsets import EMBEDDED_SCENARIO_TYPE_SUBSETS, SUBSETS


def ability_of(scenario_name: str) -> list[str]:
    """The GEMINUS subsets an embedded scenario type belongs to."""
    return [SUBSETS[i] for i in EMBEDDED_SCENARIO_TYPE_SUBSETS.get(scenario_name, ())]


def expert_shares(counts: Mapping[str, int]) -> dict[str, float]:
    """Each expert's share of the counted policy steps (empty when none were counted)."""
    total = sum(counts.values())
    return {k: v / total for k, v in sorted(counts.items())} if total else {}


def expert_steps(records: Sequence[Mapping[str, Any]]) -> Counter:
    """How many policy steps each expert drove over ``records`` (their per-step expert logs)."""
    counts: Counter = Counter()
    for record in records:
        counts.update(record.get("meta", {}).get("expert_log", []))
    return counts


def closed_loop_utilization(records: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, float]]:
    """Per ability: fraction of policy steps each expert drove (from the routes' per-step expert logs)."""
    per_ability: dict[str, Counter] = {subset: Counter() for subset in SUBSETS}
    overall: Counter = Counter()
    for record in records:
        log = record.get("meta", {}).get("expert_log", [])
        overall.update(log)
        for subset in ability_of(record["scenario_name"]):
            per_ability[subset].update(log)
    return {name: expert_shares(counts) for name, counts in [("overall", overall), *per_ability.items()]}

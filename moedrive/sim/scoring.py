"""Bench2Drive route scoring for the embedded simulator: statuses, leaderboard-worded infraction messages.

The infraction keys, penalty coefficients, composed score, success statuses and success rule are the shared ones of
:mod:`moedrive.evaluation.score` (one definition for CARLA results and simulator results alike).
"""

from __future__ import annotations

import math

from moedrive.evaluation.score import (
    INFRACTION_KEYS,
    PENALTY_FACTORS,
    STATUS_COMPLETED,
    STATUS_PERFECT,
    SUCCESS_STATUSES,
    compose_route_score,
    is_success,
    route_penalty,
)

__all__ = [
    "INFRACTION_KEYS",
    "PENALTY_FACTORS",
    "STATUS_COMPLETED",
    "STATUS_PERFECT",
    "SUCCESS_STATUSES",
    "compose_route_score",
    "is_success",
    "leaderboard_message",
    "route_penalty",
]

STATUS_FAILED = "Failed"
STATUS_BLOCKED = "Failed - Agent got blocked"
STATUS_TIMED_OUT = "Failed - Agent timed out"
STATUS_DEVIATED = "Failed - Agent deviated from the route"
STATUS_AGENT_CRASHED = "Failed - Agent crashed"  # the leaderboard's string for an exception in the agent


def leaderboard_message(kind: str, **values) -> str:
    """Infraction messages worded like the leaderboard's (so existing parsers read them)."""
    x, y = values.get("x", 0.0), values.get("y", 0.0)
    where = f"at (x={x:.3f}, y={y:.3f}, z=0.000)"
    if kind == "collision":
        return (
            f"Agent collided against object with type={values['type']} and id={values.get('id', 0)} {where}"
        )
    if kind == "red_light":
        return f"Agent ran a red light {values.get('id', 0)} {where}"
    if kind == "stop":
        return f"Agent ran a stop with id={values.get('id', 0)} {where}"
    if kind == "outside_route_lanes":
        return f"Agent went outside its route lanes for about {values['meters']:.3f} meters ({values['pct']:.2f}% of the completed route)"
    if kind == "route_dev":
        return f"Agent deviated from the route {where}"
    if kind == "vehicle_blocked":
        return f"Agent got blocked {where}"
    if kind == "route_timeout":
        return "Route timeout."
    raise ValueError(f"unknown infraction kind {kind!r}")


def mean(values: list[float]) -> float:
    return float(sum(values) / len(values)) if values else 0.0


def std(values: list[float]) -> float:
    if len(values) < 2:
        return math.nan
    m = mean(values)
    return math.sqrt(sum((v - m) ** 2 for v in values) / (len(values) - 1))

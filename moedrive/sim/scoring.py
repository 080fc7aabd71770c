"""Bench2Drive route scoring: infraction keys, penalties and the composed driving score.

``score_composed = route completion (%) x product of penalties`` with the Bench2Drive / leaderboard 2.0
coefficients (pedestrian 0.5, vehicle 0.6, layout 0.65, red light 0.7, stop sign 0.8, scenario timeout 0.7,
yield to emergency vehicle 0.7, each per occurrence; leaving the route lanes multiplies by ``1 - pct/100``).
Route timeouts, blocked agents, deviations and min-speed infractions end or annotate a route without a penalty.

When the colleague's :mod:`moedrive.evaluation.b2d_score` is importable, :func:`compose_route_score` defers to it;
this module's own composition is the fallback (the same formula).
"""

from __future__ import annotations

import math
import re

INFRACTION_KEYS: tuple[str, ...] = (
    "collisions_pedestrian",
    "collisions_vehicle",
    "collisions_layout",
    "red_light",
    "stop_infraction",
    "outside_route_lanes",
    "min_speed_infractions",
    "route_dev",
    "route_timeout",
    "vehicle_blocked",
    "scenario_timeouts",
    "yield_emergency_vehicle_infractions",
)
PENALTIES: dict[str, float] = {
    "collisions_pedestrian": 0.5,
    "collisions_vehicle": 0.6,
    "collisions_layout": 0.65,
    "red_light": 0.7,
    "stop_infraction": 0.8,
    "scenario_timeouts": 0.7,
    "yield_emergency_vehicle_infractions": 0.7,
}
STATUS_PERFECT = "Perfect"
STATUS_COMPLETED = "Completed"
STATUS_FAILED = "Failed"
STATUS_BLOCKED = "Failed - Agent got blocked"
STATUS_TIMED_OUT = "Failed - Agent timed out"
STATUS_DEVIATED = "Failed - Agent deviated from the route"
STATUS_AGENT_CRASHED = "Failed - Agent crashed"  # the leaderboard's string for an exception in the agent
SUCCESS_STATUSES = (STATUS_PERFECT, STATUS_COMPLETED)

_OUTSIDE_PCT = re.compile(r"\(([0-9.]+)% of the completed route\)")


def outside_lanes_percentage(infractions: dict[str, list]) -> float:
    """The percentage written in an ``outside_route_lanes`` message (leaderboard wording), 0 if none."""
    total = 0.0
    for message in infractions.get("outside_route_lanes", []):
        match = _OUTSIDE_PCT.search(str(message))
        if match:
            total += float(match.group(1))
    return min(total, 100.0)


def penalty_factor(infractions: dict[str, list]) -> float:
    factor = 1.0
    for key, coefficient in PENALTIES.items():
        factor *= coefficient ** len(infractions.get(key, []))
    return factor * (1.0 - outside_lanes_percentage(infractions) / 100.0)


def _local_compose(route_completion_pct: float, infractions: dict[str, list]) -> float:
    return float(route_completion_pct) * penalty_factor(infractions)


def compose_route_score(route_completion_pct: float, infractions: dict[str, list]) -> float:
    """Driving score of one route; the shared implementation when present, else the same formula here."""
    try:
        from moedrive.evaluation.b2d_score import compose_route_score as shared
    except ImportError:
        return _local_compose(route_completion_pct, infractions)
    return float(shared(route_completion_pct, infractions))


def is_success(record: dict) -> bool:
    """Bench2Drive success: Completed/Perfect and no infraction other than min-speed."""
    if record.get("status") not in SUCCESS_STATUSES:
        return False
    return all(not v for k, v in record.get("infractions", {}).items() if k != "min_speed_infractions")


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

"""The closed-loop metric, defined once: Bench2Drive's route score, success rule, abilities and their aggregation.

Every closed-loop figure moedrive reports comes from here: the simulator's ``global_record``
(:func:`moedrive.sim.closed_loop.global_record`), ``moedrive b2d-score`` and the demo
(:func:`moedrive.evaluation.b2d_score.score_results`) and the study's per-route matrices
(:func:`moedrive.study.report.route_scores`). Changing the metric is one function: :func:`compose_route_score`
for a route's score, :func:`is_success` for its success, :func:`closed_loop_score` for the aggregation.

The semantics, and where they come from (Thinklab-SJTU/Bench2Drive):

* **Route score** (``leaderboard/utils/statistics_manager.py``): ``score_composed = score_route * penalty`` where the
  penalty multiplies 0.5 per pedestrian collision, 0.6 per vehicle collision, 0.65 per layout (static) collision,
  0.7 per red light, 0.8 per stop sign, 0.7 per scenario timeout and 0.7 per failure to yield to an emergency
  vehicle, and ``(1 - pct / 100)`` for going outside the route lanes (``pct`` = the share of the completed route
  driven outside them). Minimum-speed infractions are recorded but ``unused`` (Bench2Drive removed that penalty);
  route deviation, blocked agent and route timeout end the route without a penalty factor. The leaderboard rounds
  scores to 6 decimals. The outside-lanes percentage reaches the record only inside the message, "Agent went outside
  its route lanes for about {m} meters ({pct}% of the completed route)", rounded to 2 decimals, so a score recomputed
  from a record can differ from the leaderboard's by up to ~0.005 points (it used the unrounded value).
  :func:`make_route_record` writes leaderboard-format records with these semantics (for a simulator).
* **Driving Score** (``tools/merge_route_json.py``): the sum of ``score_composed`` over the records divided by the
  number of routes of the benchmark; routes missing from the records count as zero.
* **Success** (``merge_route_json.py`` and ``tools/ability_benchmark.py``): status exactly ``Completed`` or
  ``Perfect`` and every infraction list empty except ``min_speed_infractions``. Success Rate = successes / total.
* **Abilities** (``tools/ability_benchmark.py``): a route's type (its scenario name without the ``_<n>`` suffix)
  belongs to one or more of five ability lists (:data:`BENCH2DRIVE_ABILITY_TYPES`, copied from that script; they
  differ from the training subsets: ``SequentialLaneChange``, ``T_Junction``, ``VanillaNonSignalizedTurn`` and
  ``BlockedIntersection`` in Traffic Signs). An ability's rate is the success rate over the scored routes whose type
  is in its list, each route counted once per ability; routes missing from the records are left out of the ability
  denominators (as Bench2Drive's script does). MultiAbility-Mean is the mean of the (unrounded) rates of the
  abilities that have routes.

  **Known difference**: for routes whose type is in the Traffic-Signs list, Bench2Drive's script adds a *second*
  Traffic-Signs entry that is a success when the route completion exceeds the first junction of the route (+8
  waypoints, computed with CARLA's GlobalRoutePlanner on the town map) and no red-light or stop infraction occurred.
  That needs the CARLA map, so it is not reproduced: moedrive's ``traffic_sign`` counts each route once by its
  success, and can differ from published Traffic-Sign numbers. The other four abilities follow the script exactly.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from moedrive.subsets import EMBEDDED_SCENARIO_TYPE_SUBSETS, SUBSETS

ABILITIES: tuple[str, ...] = SUBSETS
"""Ability keys of the result (``merging``, ``overtaking``, ``emergency_brake``, ``give_way``, ``traffic_sign``)."""

PENALTY_FACTORS: dict[str, float] = {
    "collisions_pedestrian": 0.5,
    "collisions_vehicle": 0.6,
    "collisions_layout": 0.65,
    "red_light": 0.7,
    "stop_infraction": 0.8,
    "scenario_timeouts": 0.7,
    "yield_emergency_vehicle_infractions": 0.7,
}
"""Per-event multiplicative penalties (Bench2Drive ``PENALTY_VALUE_DICT``), keyed by the results-file names."""

OUTSIDE_ROUTE_LANES = "outside_route_lanes"
MIN_SPEED = "min_speed_infractions"

INFRACTION_KEYS: tuple[str, ...] = (
    "collisions_layout", "collisions_pedestrian", "collisions_vehicle", "red_light", "stop_infraction",
    "outside_route_lanes", "min_speed_infractions", "yield_emergency_vehicle_infractions", "scenario_timeouts",
    "route_dev", "vehicle_blocked", "route_timeout",
)  # fmt: skip
"""Every infraction list of a Bench2Drive route record, in the leaderboard's order."""


STATUS_PERFECT = "Perfect"
STATUS_COMPLETED = "Completed"
SUCCESS_STATUSES: tuple[str, ...] = (STATUS_COMPLETED, STATUS_PERFECT)
"""The statuses a route can succeed with (:func:`is_success` also needs it free of penalised infractions)."""
ABILITY_TABLES = ("bench2drive", "embedded")


BENCH2DRIVE_ABILITY_TYPES: dict[str, frozenset[str]] = {
    "merging": frozenset({
        "CrossingBicycleFlow", "EnterActorFlow", "HighwayExit", "InterurbanActorFlow", "HighwayCutIn",
        "InterurbanAdvancedActorFlow", "MergerIntoSlowTrafficV2", "MergerIntoSlowTraffic",
        "NonSignalizedJunctionLeftTurn", "NonSignalizedJunctionRightTurn", "NonSignalizedJunctionLeftTurnEnterFlow",
        "ParkingExit", "SequentialLaneChange", "SignalizedJunctionLeftTurn", "SignalizedJunctionRightTurn",
        "SignalizedJunctionLeftTurnEnterFlow",
    }),
    "overtaking": frozenset({
        "Accident", "AccidentTwoWays", "ConstructionObstacle", "ConstructionObstacleTwoWays",
        "HazardAtSideLaneTwoWays", "HazardAtSideLane", "ParkedObstacleTwoWays", "ParkedObstacle",
        "VehicleOpensDoorTwoWays",
    }),
    "emergency_brake": frozenset({
        "BlockedIntersection", "DynamicObjectCrossing", "HardBreakRoute", "OppositeVehicleTakingPriority",
        "OppositeVehicleRunningRedLight", "ParkingCutIn", "PedestrianCrossing", "ParkingCrossingPedestrian",
        "StaticCutIn", "VehicleTurningRoute", "VehicleTurningRoutePedestrian", "ControlLoss",
    }),
    "give_way": frozenset({"InvadingTurn", "YieldToEmergencyVehicle"}),
    "traffic_sign": frozenset({
        "BlockedIntersection", "OppositeVehicleTakingPriority", "OppositeVehicleRunningRedLight",
        "PedestrianCrossing", "VehicleTurningRoute", "VehicleTurningRoutePedestrian", "EnterActorFlow",
        "CrossingBicycleFlow", "NonSignalizedJunctionLeftTurn", "NonSignalizedJunctionRightTurn",
        "NonSignalizedJunctionLeftTurnEnterFlow", "SignalizedJunctionLeftTurn", "SignalizedJunctionRightTurn",
        "SignalizedJunctionLeftTurnEnterFlow", "T_Junction", "VanillaNonSignalizedTurn",
        "VanillaSignalizedTurnEncounterGreenLight", "VanillaSignalizedTurnEncounterRedLight",
        "VanillaNonSignalizedTurnEncounterStopsign",
    }),
}  # fmt: skip
"""Bench2Drive's closed-loop ability lists (``tools/ability_benchmark.py``, keyed by moedrive's ability names)."""

_OUTSIDE_LANES_RE = re.compile(r"\(\s*([-+0-9.eE]+)\s*% of the completed route\)")
_SCENARIO_SUFFIX_RE = re.compile(r"_\d+$")


# ---------------------------------------------------------------------------------------------------------------
# Route scores (what the leaderboard's statistics manager computes per route) and success
# ---------------------------------------------------------------------------------------------------------------


def outside_route_lanes_message(meters: float, percentage: float) -> str:
    """The leaderboard's outside-lanes message (scenario_runner ``OutsideRouteLanesTest``), which carries the
    percentage a results file keeps: rounded to 3 decimals (metres) and 2 decimals (percent)."""
    return (
        f"Agent went outside its route lanes for about {round(float(meters), 3)} meters "
        f"({round(float(percentage), 2)}% of the completed route)"
    )


def outside_lanes_percentage(entry: str | float) -> float:
    """The percentage of the completed route driven outside the route lanes, from one ``outside_route_lanes``
    entry: the leaderboard's message, or a bare number (a simulator may store the percentage itself)."""
    if isinstance(entry, bool):
        raise ValueError(f"outside_route_lanes entry must be a message or a percentage, got {entry!r}")
    if isinstance(entry, int | float):
        pct = float(entry)
    else:
        match = _OUTSIDE_LANES_RE.search(str(entry))
        if match is None:
            raise ValueError(
                f"cannot read the percentage from outside_route_lanes entry {entry!r} "
                "(expected '... (<pct>% of the completed route)')"
            )
        pct = float(match.group(1))
    if not (math.isfinite(pct) and 0.0 <= pct <= 100.0):
        raise ValueError(f"outside_route_lanes percentage must be in [0, 100], got {pct!r} (from {entry!r})")
    return pct


def _check_infractions(infractions: Mapping[str, Any], where: str = "infractions") -> None:
    if not isinstance(infractions, Mapping):
        raise ValueError(f"{where} must be a dict of lists, got {type(infractions).__name__}")
    for key, value in infractions.items():
        if key not in INFRACTION_KEYS:
            raise ValueError(f"{where}: unknown infraction key {key!r}; known: {', '.join(INFRACTION_KEYS)}")
        if isinstance(value, str | bytes) or not isinstance(value, Sequence):
            raise ValueError(f"{where}[{key!r}] must be a list of events, got {type(value).__name__}")


def route_penalty(infractions: Mapping[str, Sequence[Any]]) -> float:
    """The product of Bench2Drive's infraction penalties for one route (1.0 without infractions)."""
    _check_infractions(infractions)
    penalty = 1.0
    for key, events in infractions.items():
        if key in PENALTY_FACTORS:
            penalty *= PENALTY_FACTORS[key] ** len(events)
        elif key == OUTSIDE_ROUTE_LANES:
            for entry in events:
                penalty *= 1.0 - outside_lanes_percentage(entry) / 100.0
    return penalty


def compose_route_score(route_completion_pct: float, infractions: Mapping[str, Sequence[Any]]) -> float:
    """Bench2Drive's per-route driving score: ``route completion (%) x`` :func:`route_penalty`, rounded to 6
    decimals like the leaderboard.

    Args:
        route_completion_pct: route completion in percent, 0-100.
        infractions: results-file infraction lists (``collisions_vehicle``, ``red_light``, ...; see
            :data:`INFRACTION_KEYS`). Each entry of a penalised list is one event; ``outside_route_lanes`` entries
            are the leaderboard's message or a bare percentage.

    Raises:
        ValueError: completion outside [0, 100], an unknown infraction key, or an unreadable outside-lanes entry.
    """
    completion = float(route_completion_pct)
    if not (math.isfinite(completion) and 0.0 <= completion <= 100.0):
        raise ValueError(f"route_completion_pct must be in [0, 100], got {route_completion_pct!r}")
    return round(max(completion * route_penalty(infractions), 0.0), 6)


def route_status(
    route_completion_pct: float, infractions: Mapping[str, Sequence[Any]], failure: str = ""
) -> str:
    """The leaderboard's route status: ``Perfect`` (completed, no infraction at all), ``Completed`` (completed with
    infractions, min-speed ones included) or ``Failed`` / ``Failed - <failure>`` (e.g. ``Agent got blocked``,
    ``Agent deviated from the route``, ``Agent timed out``, ``TickRuntime``)."""
    _check_infractions(infractions)
    if float(route_completion_pct) >= 100.0:
        return STATUS_COMPLETED if sum(len(v) for v in infractions.values()) > 0 else STATUS_PERFECT
    return f"Failed - {failure}" if failure else "Failed"


def make_route_record(
    route_id: str,
    scenario_name: str,
    route_completion_pct: float,
    infractions: Mapping[str, Sequence[Any]] | None = None,
    failure: str = "",
    **extra: Any,
) -> dict[str, Any]:
    """One leaderboard-format route record (what a simulator writes into ``_checkpoint.records``).

    Missing infraction lists are filled with ``[]``; ``extra`` keys (``town_name``, ``weather_id``, ``meta``, ...)
    are copied in. ``outside_route_lanes`` should hold :func:`outside_route_lanes_message` strings.
    """
    lists: dict[str, list[Any]] = {key: [] for key in INFRACTION_KEYS}
    for key, events in (infractions or {}).items():
        if key not in INFRACTION_KEYS:
            raise ValueError(f"unknown infraction key {key!r}; known: {', '.join(INFRACTION_KEYS)}")
        lists[key] = list(events)
    penalty = route_penalty(lists)
    completion = float(route_completion_pct)
    record: dict[str, Any] = {
        "route_id": route_id,
        "scenario_name": scenario_name,
        "status": route_status(completion, lists, failure),
        "num_infractions": sum(len(v) for v in lists.values()),
        "infractions": lists,
        "scores": {
            "score_route": round(completion, 6),
            "score_penalty": round(penalty, 6),
            "score_composed": compose_route_score(completion, lists),
        },
    }
    record.update(extra)
    return record


def is_success(record: Mapping[str, Any]) -> bool:
    """Bench2Drive's success rule: status ``Completed``/``Perfect`` and no infraction except min speed."""
    if record.get("status") not in SUCCESS_STATUSES:
        return False
    return not any(len(v) > 0 for k, v in record.get("infractions", {}).items() if k != MIN_SPEED)


def scenario_type(scenario_name: str, known: Iterable[str] = ()) -> str:
    """``ParkingCutIn_1`` -> ``ParkingCutIn``: the record's scenario name without the ``_<n>`` instance suffix
    (unless the whole name is itself a known type)."""
    if scenario_name in set(known):
        return scenario_name
    return _SCENARIO_SUFFIX_RE.sub("", scenario_name)


def route_abilities(scenario_name: str, table: str = "bench2drive") -> tuple[str, ...]:
    """The abilities a route of this scenario counts towards (empty for a Bench2Drive type in no list).

    Raises:
        ValueError: unknown table, or (``embedded``) a scenario type the embedded simulator does not have.
    """
    if table == "bench2drive":
        kind = scenario_type(scenario_name)
        return tuple(a for a in ABILITIES if kind in BENCH2DRIVE_ABILITY_TYPES[a])
    if table == "embedded":
        kind = scenario_type(scenario_name, EMBEDDED_SCENARIO_TYPE_SUBSETS)
        if kind not in EMBEDDED_SCENARIO_TYPE_SUBSETS:
            raise ValueError(
                f"scenario {scenario_name!r} (type {kind!r}) is not an embedded-simulator scenario type "
                f"(known: {', '.join(sorted(EMBEDDED_SCENARIO_TYPE_SUBSETS))})"
            )
        return tuple(SUBSETS[i] for i in EMBEDDED_SCENARIO_TYPE_SUBSETS[kind])
    raise ValueError(f"unknown ability table {table!r}; use one of {', '.join(ABILITY_TABLES)}")


# ---------------------------------------------------------------------------------------------------------------
# The aggregation
# ---------------------------------------------------------------------------------------------------------------


def closed_loop_score(
    records: Sequence[Mapping[str, Any]], routes_total: int | None = None, abilities: str = "bench2drive"
) -> dict[str, Any]:
    """Driving Score, Success Rate, the five ability rates and MultiAbility-Mean of per-route records: the one
    aggregation behind every closed-loop figure (see the module docstring for the semantics).

    Args:
        records: route records (``scores.score_composed``, ``status``, ``infractions``, ``scenario_name``,
            ``route_id``), each route once.
        routes_total: the number of routes of the benchmark (records missing from ``records`` count as zero in DS
            and SR); ``None``: ``len(records)``.
        abilities: the ability table: ``"bench2drive"`` (:data:`BENCH2DRIVE_ABILITY_TYPES`) or ``"embedded"``
            (moedrive's simulator scenario types).

    Returns:
        ``{"driving_score", "success_rate", "abilities": {ability: pct or None}, "multi_ability_mean",
        "ability_counts": {ability: [successes, routes]}, "successes", "routes_scored", "routes_total",
        "unmatched_scenario_types": {type: routes}, "route_shares"}`` (percentages 0-100; an ability without a
        route is ``None`` and left out of the mean). ``route_shares`` holds one list per figure, one value per
        record: ``ds`` (``score_composed``), ``success`` (0 or 100) and ``ma`` (the route's share of the
        MultiAbility mean); their means over the records are DS, SR (both when every route has a record) and
        MultiAbility-Mean, so per-route statistics (the study's intervals) describe exactly these figures.

    Raises:
        ValueError: an unknown table, ``routes_total`` not positive or below the number of records, or (table
            ``embedded``) a scenario type the embedded simulator does not have (the message names the route).
    """
    if abilities not in ABILITY_TABLES:
        raise ValueError(f"unknown abilities table {abilities!r}; use one of {', '.join(ABILITY_TABLES)}")
    scored = len(records)
    total = scored if routes_total is None else routes_total
    if total <= 0 or scored > total:
        raise ValueError(
            f"routes_total must be positive and at least the {scored} records, got {routes_total!r}"
        )
    ds = [float(r["scores"]["score_composed"]) for r in records]
    successes = [is_success(r) for r in records]
    counts = {a: [0, 0] for a in ABILITIES}
    unmatched: dict[str, int] = {}
    route_names: list[tuple[str, ...]] = []
    for rec, ok in zip(records, successes, strict=True):
        try:
            names = route_abilities(rec["scenario_name"], abilities)
        except ValueError as exc:
            raise ValueError(f"record {rec['route_id']}: {exc}") from None
        route_names.append(names)
        if not names:
            kind = scenario_type(rec["scenario_name"])
            unmatched[kind] = unmatched.get(kind, 0) + 1
        for name in names:
            counts[name][1] += 1
            counts[name][0] += int(ok)
    rates: dict[str, float | None] = {a: (100.0 * s / n if n else None) for a, (s, n) in counts.items()}
    present = [v for v in rates.values() if v is not None]
    # a route's weight in the MultiAbility mean: 1 / (abilities present x routes of the ability), per ability
    have = [a for a in ABILITIES if counts[a][1]]
    weight = [sum(1.0 / (len(have) * counts[a][1]) for a in names if a in have) for names in route_names]
    success = [100.0 * ok for ok in successes]
    return {
        "driving_score": sum(ds) / total,
        "success_rate": 100.0 * sum(successes) / total,
        "abilities": rates,
        "multi_ability_mean": sum(present) / len(present) if present else None,
        "ability_counts": counts,
        "successes": sum(successes),
        "routes_scored": scored,
        "routes_total": total,
        "unmatched_scenario_types": unmatched,
        "route_shares": {
            "ds": ds,
            "success": success,
            "ma": [s * w * scored for s, w in zip(success, weight, strict=True)],
        },
    }

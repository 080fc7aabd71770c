"""Bench2Drive closed-loop metrics from leaderboard results files: Driving Score, Success Rate, abilities.

A results file is what the Bench2Drive leaderboard writes to ``CHECKPOINT_ENDPOINT`` (``_checkpoint.records`` plus
``global_record``, ``progress``, ``values``...), or the ``merged.json`` that Bench2Drive's
``tools/merge_route_json.py`` builds from several of them (``_checkpoint.records`` plus ``"driving score"``,
``"success rate"`` and ``"eval num"``). Each record carries ``route_id`` (``RouteScenario_<id>_rep<k>``),
``scenario_name`` (``<ScenarioType>_<n>``, e.g. ``ParkingCutIn_1``), ``status``, ``infractions`` (infraction name ->
list of messages), ``scores`` (``score_route``, ``score_penalty``, ``score_composed``; 0-100, 0-1, 0-100) and ``meta``.

The semantics reproduced here, and where they come from (Thinklab-SJTU/Bench2Drive):

* **Route score** (``leaderboard/utils/statistics_manager.py``): ``score_composed = score_route * penalty`` where the
  penalty multiplies 0.5 per pedestrian collision, 0.6 per vehicle collision, 0.65 per layout (static) collision,
  0.7 per red light, 0.8 per stop sign, 0.7 per scenario timeout and 0.7 per failure to yield to an emergency
  vehicle, and ``(1 - pct / 100)`` for going outside the route lanes (``pct`` = the share of the completed route
  driven outside them). Minimum-speed infractions are recorded but ``unused`` (Bench2Drive removed that penalty);
  route deviation, blocked agent and route timeout end the route without a penalty factor. The leaderboard rounds
  scores to 6 decimals. The outside-lanes percentage reaches the record only inside the message, "Agent went outside
  its route lanes for about {m} meters ({pct}% of the completed route)", rounded to 2 decimals, so a score recomputed
  from a record can differ from the leaderboard's by up to ~0.005 points (it used the unrounded value).
  :func:`compose_route_score` implements this so a simulator can write leaderboard-format records
  (:func:`make_route_record`) with the same semantics.
* **Driving Score** (``tools/merge_route_json.py``): the sum of ``score_composed`` over the records divided by the
  number of routes of the benchmark (220 for Bench2Drive); routes missing from the file count as zero. The
  leaderboard's own ``global_record.scores_mean.score_composed`` is the same mean over the routes of its route file,
  whose number it stores as ``_checkpoint.progress = [done, total]``.
* **Success** (``merge_route_json.py`` and ``tools/ability_benchmark.py``): status exactly ``Completed`` or
  ``Perfect`` and every infraction list empty except ``min_speed_infractions``. Success Rate = successes / total.
* **The total** (:func:`routes_total_of`): an explicit ``routes_total`` wins; otherwise the file's
  ``_checkpoint.progress[1]`` (the route file it was driven from: 220 for a Bench2Drive run, 100 for
  ``moedrive drive --routes-per-type 10``; several files: the sum of theirs); otherwise, for a file that carries no
  progress (``merge_route_json.py``'s ``merged.json``), Bench2Drive's 220. More records than the total is an error.
* **Abilities** (``tools/ability_benchmark.py``): a route's type (its scenario name without the ``_<n>`` suffix)
  belongs to one or more of five ability lists (:data:`BENCH2DRIVE_ABILITY_TYPES`, copied from that script; they
  differ from the training subsets: ``SequentialLaneChange``, ``T_Junction``, ``VanillaNonSignalizedTurn`` and
  ``BlockedIntersection`` in Traffic Signs). An ability's rate is the success rate over the scored routes whose type
  is in its list, each route counted once per ability; routes missing from the file are left out of the ability
  denominators (as Bench2Drive's script does). MultiAbility-Mean is the mean of the five.

  **Known difference**: for routes whose type is in the Traffic-Signs list, Bench2Drive's script adds a *second*
  Traffic-Signs entry that is a success when the route completion exceeds the first junction of the route (+8
  waypoints, computed with CARLA's GlobalRoutePlanner on the town map) and no red-light or stop infraction occurred.
  That needs the CARLA map, so it is not reproduced: moedrive's ``traffic_sign`` counts each route once by its
  success, and can differ from published Traffic-Sign numbers. The other four abilities follow the script exactly.
* **Duplicate route ids**: within one file the leaderboard never duplicates a route (on ``--resume`` it overwrites
  the record at the route's index, so the re-run wins); duplicates appear when several files are merged.
  ``merge_route_json.py`` keeps every record (and warns when their number is not 220); ``ability_benchmark.py``
  uses the first record of a route id. moedrive's default ``duplicates="last"`` keeps the latest record of each
  route id, i.e. the leaderboard's own resume semantics; ``"first"`` and ``"all"`` reproduce the two scripts.
  Duplicates are always reported (``duplicates`` in the result).
"""

from __future__ import annotations

import json
import math
import operator
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from moedrive.scenarios import EMBEDDED_SCENARIO_TYPE_SUBSETS, SUBSET_TITLES, SUBSETS

ABILITIES: tuple[str, ...] = SUBSETS
"""Ability keys of the result (``merging``, ``overtaking``, ``emergency_brake``, ``give_way``, ``traffic_sign``)."""

BENCH2DRIVE_ROUTES_TOTAL = 220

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
NO_PENALTY: tuple[str, ...] = (MIN_SPEED, "route_dev", "vehicle_blocked", "route_timeout")
"""Recorded without a penalty factor (min speed is 'unused' in Bench2Drive; the others end the route)."""

INFRACTION_KEYS: tuple[str, ...] = (
    "collisions_layout", "collisions_pedestrian", "collisions_vehicle", "red_light", "stop_infraction",
    "outside_route_lanes", "min_speed_infractions", "yield_emergency_vehicle_infractions", "scenario_timeouts",
    "route_dev", "vehicle_blocked", "route_timeout",
)  # fmt: skip
"""Every infraction list of a Bench2Drive route record, in the leaderboard's order."""

SUCCESS_STATUSES = ("Completed", "Perfect")
DUPLICATE_POLICIES = ("last", "first", "all")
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


class ResultsFormatError(ValueError):
    """A results file (or dict) that is not in the Bench2Drive leaderboard format; the message names the key."""


# ---------------------------------------------------------------------------------------------------------------
# Route scores (what the leaderboard's statistics manager computes per route)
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
        return "Completed" if sum(len(v) for v in infractions.values()) > 0 else "Perfect"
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
# Results files
# ---------------------------------------------------------------------------------------------------------------


def _number(value: Any) -> bool:
    if not isinstance(value, int | float) or isinstance(value, bool):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:  # an int beyond float range (10**400)
        return False


def _validated_records(data: Any, source: str) -> list[dict[str, Any]]:
    if not isinstance(data, Mapping):
        raise ResultsFormatError(f"{source}: a results file is a JSON object, got {type(data).__name__}")
    checkpoint = data.get("_checkpoint")
    if checkpoint is None:
        raise ResultsFormatError(
            f"{source}: missing key '_checkpoint' (not a Bench2Drive leaderboard results file)"
        )
    if not isinstance(checkpoint, Mapping):
        raise ResultsFormatError(
            f"{source}: '_checkpoint' must be an object, got {type(checkpoint).__name__}"
        )
    records = checkpoint.get("records")
    if records is None:
        raise ResultsFormatError(f"{source}: missing key '_checkpoint.records'")
    if not isinstance(records, list):
        raise ResultsFormatError(
            f"{source}: '_checkpoint.records' must be a list, got {type(records).__name__}"
        )
    for i, rec in enumerate(records):
        where = f"{source}: _checkpoint.records[{i}]"
        if not isinstance(rec, Mapping):
            raise ResultsFormatError(f"{where} must be an object, got {type(rec).__name__}")
        for key in ("route_id", "scenario_name", "status"):
            if key not in rec:
                raise ResultsFormatError(f"{where}: missing key {key!r}")
            if not isinstance(rec[key], str):
                raise ResultsFormatError(f"{where}: {key!r} must be a string, got {rec[key]!r}")
        where = f"{where} ({rec['route_id']})"
        scores = rec.get("scores")
        if not isinstance(scores, Mapping):
            raise ResultsFormatError(f"{where}: missing key 'scores' (an object with 'score_composed')")
        if "score_composed" not in scores:
            raise ResultsFormatError(f"{where}: missing key 'scores.score_composed'")
        composed = scores["score_composed"]
        if not _number(composed) or not (0.0 <= composed <= 100.0 + 1e-6):
            raise ResultsFormatError(
                f"{where}: 'scores.score_composed' must be a number in [0, 100], got {composed!r}"
            )
        infractions = rec.get("infractions")
        if not isinstance(infractions, Mapping):
            raise ResultsFormatError(f"{where}: missing key 'infractions' (an object of lists)")
        for key, value in infractions.items():
            if not isinstance(value, list):
                raise ResultsFormatError(
                    f"{where}: 'infractions.{key}' must be a list, got {type(value).__name__}"
                )
    return [dict(r) for r in records]


def _leaderboard_reported(data: Mapping[str, Any]) -> dict[str, float]:
    """The totals a file carries itself (the leaderboard's global record, or merge_route_json's figures)."""
    out: dict[str, float] = {}
    checkpoint = data.get("_checkpoint", {})
    global_record = checkpoint.get("global_record") if isinstance(checkpoint, Mapping) else None
    if isinstance(global_record, Mapping):
        mean = global_record.get("scores_mean")
        if isinstance(mean, Mapping) and _number(mean.get("score_composed")):
            out["leaderboard_driving_score"] = float(mean["score_composed"])
            progress = checkpoint.get("progress")
            if isinstance(progress, list) and len(progress) == 2 and _number(progress[1]):
                out["leaderboard_routes_total"] = int(progress[1])
    if _number(data.get("driving score")):
        out["merged_driving_score"] = float(data["driving score"])
    if _number(data.get("success rate")):
        out["merged_success_rate"] = 100.0 * float(data["success rate"])  # the script stores a fraction
    if _number(data.get("eval num")):
        out["merged_eval_num"] = int(data["eval num"])
    return out


ROUTES_TOTAL_FROM_FILE = "file"
"""``routes_total`` value: take the total from the results' ``_checkpoint.progress`` (see :func:`routes_total_of`)."""


def progress_total(data: Mapping[str, Any], source: str = "results") -> int | None:
    """The route total a results dict states itself (``_checkpoint.progress[1]``), ``None`` when it has none.

    The leaderboard writes ``progress = [routes done, routes in the route file]`` (an empty list before the first
    route). Raises :class:`ResultsFormatError` for a malformed progress (not two integers, total not positive, or
    more done than the total).
    """
    checkpoint = data.get("_checkpoint") if isinstance(data, Mapping) else None
    progress = checkpoint.get("progress") if isinstance(checkpoint, Mapping) else None
    if progress is None or progress == []:
        return None
    ok = (
        isinstance(progress, list)
        and len(progress) == 2
        and all(_number(v) and float(v).is_integer() for v in progress)
        and 0 <= progress[0] <= progress[1]
        and progress[1] > 0
    )
    if not ok:
        raise ResultsFormatError(
            f"{source}: '_checkpoint.progress' must be [done, total] with 0 <= done <= total and total > 0, "
            f"got {progress!r}"
        )
    return int(progress[1])


def routes_total_of(
    parts: Sequence[tuple[str, Mapping[str, Any]]], routes_total: int | str | None = ROUTES_TOTAL_FROM_FILE
) -> tuple[int | None, str]:
    """The number of routes to divide by, and where it came from (printed beside the scores).

    Args:
        parts: ``(source, results dict)`` of every file of one evaluation.
        routes_total: an integer (given by the user: wins), ``None`` (the number of routes scored, resolved by
            :func:`score_results`) or :data:`ROUTES_TOTAL_FROM_FILE`: the sum of the files'
            ``_checkpoint.progress[1]``, or Bench2Drive's 220 when no file has a progress.

    Returns:
        ``(total or None, origin)`` with origin ``"given"``, ``"routes scored"``, ``"_checkpoint.progress"`` or
        ``"Bench2Drive default (no _checkpoint.progress in the file)"``.

    Raises:
        ResultsFormatError: a malformed progress, or only some of several files carrying one (the total is then
            unknown: pass it).
    """
    if routes_total is None:
        return None, "routes scored"
    if routes_total != ROUTES_TOTAL_FROM_FILE:
        try:
            if isinstance(routes_total, bool | str):
                raise TypeError
            value = operator.index(routes_total)  # int, numpy integers
        except TypeError:
            raise ValueError(
                f"routes_total must be an integer, None or {ROUTES_TOTAL_FROM_FILE!r}, got {routes_total!r}"
            ) from None
        return value, "given"
    totals = {source: progress_total(data, source) for source, data in parts}
    known = {s: t for s, t in totals.items() if t is not None}
    if not known:
        return BENCH2DRIVE_ROUTES_TOTAL, "Bench2Drive default (no _checkpoint.progress in the file)"
    if len(known) < len(totals):
        lacking = next(s for s, t in totals.items() if t is None)
        raise ResultsFormatError(
            f"{lacking}: no '_checkpoint.progress' while {len(known)} other file(s) have one, so the number of "
            "routes is unknown; pass --routes-total N"
        )
    return sum(known.values()), "_checkpoint.progress"


def _dedupe(records: list[dict[str, Any]], policy: str) -> tuple[list[dict[str, Any]], dict[str, int]]:
    counts: dict[str, int] = {}
    for rec in records:
        counts[rec["route_id"]] = counts.get(rec["route_id"], 0) + 1
    duplicates = {rid: n for rid, n in counts.items() if n > 1}
    if policy == "all" or not duplicates:
        return records, duplicates
    chosen: dict[str, dict[str, Any]] = {}
    for rec in records:
        if policy == "last" or rec["route_id"] not in chosen:
            chosen[rec["route_id"]] = rec
    keep = {id(r) for r in chosen.values()}
    return [r for r in records if id(r) in keep], duplicates


def score_results(
    data: Mapping[str, Any],
    routes_total: int | str | None = ROUTES_TOTAL_FROM_FILE,
    abilities: str = "bench2drive",
    *,
    duplicates: str = "last",
    source: str = "results",
    routes_total_origin: str | None = None,
) -> dict[str, Any]:
    """Driving Score, Success Rate and the five ability success rates of one results dict.

    Args:
        data: a parsed leaderboard results file (``{"_checkpoint": {"records": [...]}, ...}``).
        routes_total: the number of routes of the benchmark; routes missing from ``data`` count as zero.
            ``"file"`` (default, :data:`ROUTES_TOTAL_FROM_FILE`): ``data``'s ``_checkpoint.progress[1]``, or
            Bench2Drive's 220 when it has none (:func:`routes_total_of`). ``None``: the number of routes scored.
        abilities: ``"bench2drive"`` (Bench2Drive's closed-loop ability lists) or ``"embedded"`` (moedrive's
            simulator scenario types, :data:`moedrive.scenarios.EMBEDDED_SCENARIO_TYPE_SUBSETS`).
        duplicates: what to do with several records of one route id: ``"last"`` (default, the leaderboard's
            resume semantics), ``"first"`` (``ability_benchmark.py``) or ``"all"`` (``merge_route_json.py``).
        source: a name for error messages (the file path).
        routes_total_origin: where an integer ``routes_total`` came from (reported; default ``"given"``), e.g.
            when the caller resolved it from several files with :func:`routes_total_of`.

    Returns:
        ``{"driving_score", "success_rate", "abilities": {ability: pct or None}, "multi_ability_mean",
        "routes_scored", "routes_total", "routes_total_origin"}`` (percentages 0-100; an ability with no route is ``None`` and left out of
        the mean) plus ``ability_counts`` (``[successes, routes]``), ``duplicates`` (route id -> records),
        ``duplicate_policy``, ``unmatched_scenario_types`` and ``reported`` (the totals the file states itself).

    Raises:
        ResultsFormatError: a missing or malformed key (named in the message), or more routes than
            ``routes_total``.
        ValueError: an unknown ``abilities`` table or ``duplicates`` policy, or an unknown embedded scenario.
    """
    if abilities not in ABILITY_TABLES:
        raise ValueError(f"unknown abilities table {abilities!r}; use one of {', '.join(ABILITY_TABLES)}")
    if duplicates not in DUPLICATE_POLICIES:
        raise ValueError(
            f"unknown duplicates policy {duplicates!r}; use one of {', '.join(DUPLICATE_POLICIES)}"
        )
    records, dup_counts = _dedupe(_validated_records(data, source), duplicates)
    scored = len(records)
    resolved, origin = routes_total_of([(source, data)], routes_total)
    if resolved is not None and origin == "given" and routes_total_origin:
        origin = routes_total_origin
    total = scored if resolved is None else resolved
    if total <= 0:
        raise ResultsFormatError(f"{source}: routes_total must be positive, got {routes_total!r}")
    if scored > total:
        dup = f", {len(dup_counts)} route id(s) duplicated" if dup_counts else ""
        raise ResultsFormatError(
            f"{source}: {scored} route records but the total is {total} routes ({origin}{dup}); "
            "pass the right total (--routes-total N, or 'auto' for the records' count)"
        )

    composed = sum(float(r["scores"]["score_composed"]) for r in records)
    successes = [is_success(r) for r in records]
    counts = {a: [0, 0] for a in ABILITIES}
    unmatched: dict[str, int] = {}
    for rec, ok in zip(records, successes, strict=True):
        try:
            names = route_abilities(rec["scenario_name"], abilities)
        except ValueError as exc:
            raise ResultsFormatError(f"{source}: record {rec['route_id']}: {exc}") from None
        if not names:
            kind = scenario_type(rec["scenario_name"])
            unmatched[kind] = unmatched.get(kind, 0) + 1
        for name in names:
            counts[name][1] += 1
            counts[name][0] += int(ok)
    ability_pct: dict[str, float | None] = {a: (100.0 * s / n if n else None) for a, (s, n) in counts.items()}
    present = [v for v in ability_pct.values() if v is not None]
    return {
        "driving_score": composed / total,
        "success_rate": 100.0 * sum(successes) / total,
        "abilities": ability_pct,
        "multi_ability_mean": sum(present) / len(present) if present else None,
        "routes_scored": scored,
        "routes_total": total,
        "routes_total_origin": origin,
        "ability_counts": counts,
        "ability_table": abilities,
        "duplicates": dup_counts,
        "duplicate_policy": duplicates,
        "unmatched_scenario_types": unmatched,
        "reported": _leaderboard_reported(data),
    }


MAX_JSON_DEPTH = 64
"""Deepest nesting of arrays/objects read from a results file (a leaderboard file nests 6 deep)."""
MAX_INT_DIGITS = 30
"""Longest integer read from a results file; beyond it a number is refused, not converted (10**400)."""
_JSON_STRING_RE = re.compile(r'"(?:[^"\\]|\\.)*"')
_JSON_BRACKETS_RE = re.compile(r"[\[\]{}]")


def json_depth(text: str) -> int:
    """The deepest nesting of arrays and objects in JSON ``text`` (brackets inside strings do not count)."""
    depth = deepest = 0
    for bracket in _JSON_BRACKETS_RE.findall(_JSON_STRING_RE.sub("", text)):
        depth += 1 if bracket in "[{" else -1
        deepest = max(deepest, depth)
    return deepest


def _refuse_number(source: str, text: str, why: str) -> Any:
    shown = text if len(text) <= 24 else f"{text[:12]}...{text[-4:]} ({len(text)} characters)"
    raise ResultsFormatError(f"{source}: number {shown} {why}")


def parse_results_json(text: str, source: str = "results") -> dict[str, Any]:
    """Strict JSON of a results file: a top-level object, nesting up to :data:`MAX_JSON_DEPTH`, finite numbers
    only (no ``NaN``/``Infinity``, no float overflow such as ``1e400``), integers of at most
    :data:`MAX_INT_DIGITS` digits. Anything else raises :class:`ResultsFormatError` naming ``source``."""
    depth = json_depth(text)
    if depth > MAX_JSON_DEPTH:
        raise ResultsFormatError(
            f"{source}: nested {depth} levels deep; a results file nests at most {MAX_JSON_DEPTH}"
        )

    def parse_int(digits: str) -> int:
        if len(digits.lstrip("-")) > MAX_INT_DIGITS:
            _refuse_number(source, digits, f"has more than {MAX_INT_DIGITS} digits")
        return int(digits)

    def parse_float(digits: str) -> float:
        value = float(digits)
        if not math.isfinite(value):
            _refuse_number(source, digits, "is outside the range of a float")
        return value

    def parse_constant(name: str) -> Any:
        raise ResultsFormatError(f"{source}: {name} is not a JSON number (the file must hold finite numbers)")

    try:
        data = json.loads(text, parse_int=parse_int, parse_float=parse_float, parse_constant=parse_constant)
    except json.JSONDecodeError as exc:
        raise ResultsFormatError(f"{source}: not valid JSON ({exc})") from exc
    except RecursionError:  # deeper than Python's parser goes, despite the depth check (odd text)
        raise ResultsFormatError(f"{source}: nested too deeply to read") from None
    if not isinstance(data, Mapping):
        raise ResultsFormatError(
            f"{source}: a results file is a JSON object (with _checkpoint.records), got a JSON "
            f"{_JSON_TYPE_NAMES.get(type(data), type(data).__name__)}"
        )
    return data


_JSON_TYPE_NAMES = {list: "array", str: "string", int: "number", float: "number", bool: "boolean"}
_JSON_TYPE_NAMES[type(None)] = "null"


def load_results(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read one results JSON file (:func:`parse_results_json`).

    Raises:
        ResultsFormatError: unreadable, not JSON, or not a results object (the message names the path).
    """
    source = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except OSError as exc:
        raise ResultsFormatError(f"{source}: cannot read: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise ResultsFormatError(f"{source}: not UTF-8 text ({exc.reason} at byte {exc.start})") from exc
    return parse_results_json(text, source)


def results_files(paths: Sequence[str | os.PathLike[str]]) -> list[Path]:
    """Expand result paths: files as given, a directory to its ``*.json`` files (sorted; Bench2Drive's own
    ``merged.json`` is skipped there, as ``merge_route_json.py`` does)."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(f for f in p.glob("*.json") if f.name != "merged.json")
            if not found:
                raise ResultsFormatError(f"{p}: no *.json results files in this directory")
            out.extend(found)
        else:
            out.append(p)
    return out


def merge_results(parts: Sequence[tuple[str, Mapping[str, Any]]]) -> dict[str, Any]:
    """Concatenate the records of several results dicts (e.g. the per-GPU files of a multi-process evaluation),
    in the given order. A single part is returned with its own totals; merged parts carry the records and, when
    every part has a ``_checkpoint.progress``, their summed progress (the total of the whole evaluation)."""
    if len(parts) == 1:
        return dict(parts[0][1])
    records: list[dict[str, Any]] = []
    for source, data in parts:
        records.extend(_validated_records(data, source))
    merged: dict[str, Any] = {"records": records}
    totals = [progress_total(data, source) for source, data in parts]
    if all(t is not None for t in totals):
        done = sum(int(data["_checkpoint"]["progress"][0]) for _, data in parts)
        merged["progress"] = [done, sum(totals)]
    return {"_checkpoint": merged}


def format_report(result: Mapping[str, Any], source: str = "") -> str:
    """A short human-readable table of :func:`score_results`' output."""

    def pct(v: float | None) -> str:
        return "   n/a" if v is None else f"{v:6.2f}"

    head = f"Bench2Drive score{f' of {source}' if source else ''}"
    total = result["routes_total"]
    origin = result.get("routes_total_origin", "")
    lines = [
        head,
        f"  routes scored        {result['routes_scored']} of {total}"
        f" (total: {origin or 'given'}; abilities: {result.get('ability_table', 'bench2drive')})",
        f"  Driving Score        {result['driving_score']:6.2f}  (sum / {total} routes)",
        f"  Success Rate         {result['success_rate']:6.2f}  (successes / {total} routes)",
    ]
    for name in ABILITIES:
        s, n = result["ability_counts"][name]
        lines.append(f"  {SUBSET_TITLES[name]:<20} {pct(result['abilities'][name])}  ({s}/{n})")
    lines.append(f"  MultiAbility-Mean    {pct(result['multi_ability_mean'])}")
    reported = result.get("reported") or {}
    if "leaderboard_driving_score" in reported:
        lines.append(
            f"  file's own DS        {reported['leaderboard_driving_score']:6.2f}"
            f" (leaderboard global record, over {reported.get('leaderboard_routes_total', '?')} routes)"
        )
    if "merged_driving_score" in reported:
        lines.append(f"  file's own DS        {reported['merged_driving_score']:6.2f} (merge_route_json)")
    if "merged_success_rate" in reported:
        lines.append(f"  file's own SR        {reported['merged_success_rate']:6.2f} (merge_route_json)")
    return "\n".join(lines)


def warnings_for(result: Mapping[str, Any]) -> list[str]:
    """Things a user should know about a score: duplicates, missing routes, types in no ability list."""
    out: list[str] = []
    dups = result.get("duplicates") or {}
    if dups:
        listed = ", ".join(f"{rid} x{n}" for rid, n in sorted(dups.items()))
        out.append(
            f"{len(dups)} route id(s) appear more than once ({listed}); policy '{result['duplicate_policy']}'"
        )
    missing = result["routes_total"] - result["routes_scored"]
    if missing > 0:
        out.append(f"{missing} of {result['routes_total']} routes have no record and count as zero")
    unmatched = result.get("unmatched_scenario_types") or {}
    if unmatched:
        out.append(
            "scenario types in no ability list: "
            + ", ".join(f"{k} ({v})" for k, v in sorted(unmatched.items()))
        )
    return out

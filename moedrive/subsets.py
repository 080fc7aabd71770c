"""GEMINUS' five scenario subsets and the Bench2Drive scenario types that make them up.

Subset ids follow the paper: Merging 0, Overtaking 1, EmergencyBrake 2, GiveWay 3, TrafficSign 4. A clip's
subsets are decided by its scenario type (the prefix of the clip folder name). Some types belong to two subsets
(TrafficSign overlaps Merging and EmergencyBrake); :func:`single_label` picks the one target the scenario-aware
router is trained on.

Single-label rule (documented choice): by default an overlapping type takes its **TrafficSign** label
(``rule="last"``, the highest subset id). The paper's Table V shows the Traffic Sign expert carrying most Merging
samples (54.40%) while Merging router accuracy is 32.85%, which is what this rule produces; ``rule="first"``
gives the other reading (the first subset listed).
"""

from __future__ import annotations

from collections.abc import Iterable

SUBSETS: tuple[str, ...] = ("merging", "overtaking", "emergency_brake", "give_way", "traffic_sign")
"""Subset names as they appear in outputs (``expert_utilization`` keys, tables)."""

SUBSET_TITLES: dict[str, str] = {
    "merging": "Merging",
    "overtaking": "Overtaking",
    "emergency_brake": "Emergency Brake",
    "give_way": "Give Way",
    "traffic_sign": "Traffic Sign",
}

MERGING, OVERTAKING, EMERGENCY_BRAKE, GIVE_WAY, TRAFFIC_SIGN = range(5)

EXPERT_COLOURS: dict[str, tuple[int, int, int]] = {
    # RGB of each expert in the paper's Fig. 6; also the synthetic data's scenario cues and every plot's colours.
    "global": (0, 0, 0),
    "merging": (255, 220, 50),
    "overtaking": (200, 100, 255),
    "emergency_brake": (240, 80, 80),
    "give_way": (0, 150, 255),
    "traffic_sign": (100, 200, 0),
}

_MERGING_TYPES = (
    "CrossingBicycleFlow*", "EnterActorFlow*", "HighwayCutIn", "HighwayExit", "InterurbanActorFlow",
    "InterurbanAdvancedActorFlow", "LaneChange", "MergerIntoSlowTraffic", "MergerIntoSlowTrafficV2",
    "NonSignalizedJunctionLeftTurn*", "NonSignalizedJunctionLeftTurnEnterFlow*", "NonSignalizedJunctionRightTurn*",
    "ParkingExit", "SignalizedJunctionLeftTurn*", "SignalizedJunctionLeftTurnEnterFlow*",
    "SignalizedJunctionRightTurn*",
)  # fmt: skip
_OVERTAKING_TYPES = (
    "Accident", "AccidentTwoWays", "ConstructionObstacle", "ConstructionObstacleTwoWays", "HazardAtSideLane",
    "HazardAtSideLaneTwoWays", "ParkedObstacle", "ParkedObstacleTwoWays", "VehicleOpensDoorTwoWays",
)  # fmt: skip
_EMERGENCY_BRAKE_TYPES = (
    "BlockedIntersection", "ControlLoss", "DynamicObjectCrossing", "HardBreakRoute",
    "OppositeVehicleRunningRedLight+", "OppositeVehicleTakingPriority+", "ParkingCrossingPedestrian",
    "ParkingCutIn", "PedestrianCrossing+", "StaticCutIn", "VehicleTurningRoute+", "VehicleTurningRoutePedestrian+",
)  # fmt: skip
_GIVE_WAY_TYPES = ("InvadingTurn", "YieldToEmergencyVehicle")
_TRAFFIC_SIGN_ONLY = (
    "TJunction", "VanillaNonSignalizedTurnEncounterStopsign", "VanillaSignalizedTurnEncounterGreenLight",
    "VanillaSignalizedTurnEncounterRedLight",
)  # fmt: skip


def _build_table() -> dict[str, tuple[int, ...]]:
    table: dict[str, list[int]] = {}
    for subset, names in (
        (MERGING, _MERGING_TYPES),
        (OVERTAKING, _OVERTAKING_TYPES),
        (EMERGENCY_BRAKE, _EMERGENCY_BRAKE_TYPES),
        (GIVE_WAY, _GIVE_WAY_TYPES),
    ):
        for raw in names:
            name = raw.rstrip("*+")
            table.setdefault(name, []).append(subset)
            if raw != name:  # marked: also TrafficSign
                table[name].append(TRAFFIC_SIGN)
    for name in _TRAFFIC_SIGN_ONLY:
        table.setdefault(name, []).append(TRAFFIC_SIGN)
    return {k: tuple(sorted(set(v))) for k, v in table.items()}


SCENARIO_TYPE_SUBSETS: dict[str, tuple[int, ...]] = _build_table()
"""Bench2Drive training scenario type -> the subset ids it belongs to (sorted)."""


class UnknownScenarioError(ValueError):
    pass


def subsets_of(scenario_type: str, table: str = "bench2drive") -> tuple[int, ...]:
    """Subset ids of a scenario type in a table (``bench2drive`` or ``embedded``); raises for an unknown type."""
    try:
        types = SCENARIO_TABLES[table]
    except KeyError:
        raise ValueError(f"unknown scenario table {table!r}; known: {sorted(SCENARIO_TABLES)}") from None
    try:
        return types[scenario_type]
    except KeyError:
        raise UnknownScenarioError(
            f"unknown scenario type {scenario_type!r}: not in the {table!r} subset table "
            f"(known: {', '.join(sorted(types))})"
        ) from None


def single_label(subsets: Iterable[int], rule: str = "last") -> int:
    """The one router target for a sample with these subsets (see the module docstring)."""
    ids = sorted(set(subsets))
    if not ids:
        raise ValueError("a sample needs at least one scenario subset")
    if rule == "last":
        return ids[-1]
    if rule == "first":
        return ids[0]
    raise ValueError(f"unknown single-label rule {rule!r}; use 'first' or 'last'")


def scenario_type_of_clip(clip_name: str) -> str:
    """``Accident_Town03_Route101_Weather23`` -> ``Accident`` (everything before ``_Town``)."""
    head, sep, _ = clip_name.partition("_Town")
    if not sep or not head:
        raise UnknownScenarioError(
            f"clip folder {clip_name!r} is not named <ScenarioType>_Town<XX>_Route<id>_Weather<id>"
        )
    return head


EMBEDDED_SCENARIO_TYPE_SUBSETS: dict[str, tuple[int, ...]] = {
    # moedrive's embedded simulator (moedrive.sim): scenario type -> subset ids. Two types per ability, and a
    # third Traffic-sign type appended last (appending keeps every earlier route id and seed).
    "SimOnRampMerge": (MERGING,),
    "SimCutIn": (MERGING,),
    "SimStaticObstacle": (OVERTAKING,),
    "SimSlowLeader": (OVERTAKING,),
    "SimLeaderHardBrake": (EMERGENCY_BRAKE,),
    "SimCrossingPedestrian": (EMERGENCY_BRAKE,),
    "SimUnsignalizedIntersection": (GIVE_WAY,),
    "SimRoundabout": (GIVE_WAY,),
    "SimTrafficLight": (TRAFFIC_SIGN,),
    "SimSpeedLimit": (TRAFFIC_SIGN,),
    "SimSignedJunction": (TRAFFIC_SIGN,),
}
"""The embedded simulator's scenario types and the GEMINUS subset each trains (and is scored) under."""


def embedded_subset(sim_type: str) -> str:
    """The subset (and scene expert) name of an embedded scenario type: ``merging`` for ``SimOnRampMerge``."""
    return SUBSETS[EMBEDDED_SCENARIO_TYPE_SUBSETS[sim_type][0]]


SCENARIO_TABLES: dict[str, dict[str, tuple[int, ...]]] = {
    "bench2drive": SCENARIO_TYPE_SUBSETS,
    "embedded": EMBEDDED_SCENARIO_TYPE_SUBSETS,
}

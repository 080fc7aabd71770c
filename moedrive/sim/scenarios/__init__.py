"""The embedded scenario suite: eleven scenario types (two per GEMINUS ability, three for Traffic sign) and their
seeded routes.

A route is ``(scenario type, seed)``; :func:`suite` lists ``n`` routes per type with stable ids, and
:func:`make_env` builds and resets the environment of a route. The type -> ability table lives in
:data:`moedrive.subsets.EMBEDDED_SCENARIO_TYPE_SUBSETS`.
"""

from __future__ import annotations

from dataclasses import dataclass

from moedrive.sim.scenarios.base import SimEnv
from moedrive.sim.scenarios.highway import (
    SimCrossingPedestrian,
    SimCutIn,
    SimLeaderHardBrake,
    SimOnRampMerge,
    SimSlowLeader,
    SimSpeedLimit,
    SimStaticObstacle,
)
from moedrive.sim.scenarios.junctions import SimRoundabout, SimTrafficLight, SimUnsignalizedIntersection
from moedrive.sim.scenarios.signs import SimSignedJunction
from moedrive.subsets import EMBEDDED_SCENARIO_TYPE_SUBSETS, embedded_subset

SCENARIO_CLASSES: dict[str, type[SimEnv]] = {
    cls.sim_type: cls
    for cls in (
        SimOnRampMerge,
        SimCutIn,
        SimStaticObstacle,
        SimSlowLeader,
        SimLeaderHardBrake,
        SimCrossingPedestrian,
        SimUnsignalizedIntersection,
        SimRoundabout,
        SimTrafficLight,
        SimSpeedLimit,
        SimSignedJunction,
    )
}
"""Scenario type name -> environment class, in the order of :data:`EMBEDDED_SCENARIO_TYPE_SUBSETS`."""

assert set(SCENARIO_CLASSES) == set(EMBEDDED_SCENARIO_TYPE_SUBSETS), "sim types and the subset table disagree"
SCENARIO_TYPES: tuple[str, ...] = tuple(EMBEDDED_SCENARIO_TYPE_SUBSETS)

ROUTE_ID_STRIDE = 10000
"""Route ids of one type are ``ROUTE_ID_STRIDE * type_index + k``: unique across the suite for ``k`` < 10000."""
SEED_STRIDE = 1000
"""Route seeds of one type are ``base_seed + SEED_STRIDE * type_index + k``."""


@dataclass(frozen=True)
class RouteSpec:
    """One benchmark route: a scenario type and the seed that draws its layout and traffic."""

    sim_type: str
    seed: int
    route_id: int

    @property
    def name(self) -> str:
        """Stable route name ``<SimType>_Route<id>`` (the clip name adds the town and weather parts)."""
        return f"{self.sim_type}_Route{self.route_id}"

    @property
    def ability(self) -> str:
        return embedded_subset(self.sim_type)

    @property
    def clip_name(self) -> str:
        """Bench2Drive clip folder name: ``<SimType>_Town01_Route<id>_Weather0``."""
        return f"{self.sim_type}_Town01_Route{self.route_id}_Weather0"


def suite(
    n_routes_per_type: int,
    base_seed: int = 0,
    types: tuple[str, ...] | None = None,
    first_index: int = 0,
) -> list[RouteSpec]:
    """``n_routes_per_type`` routes of every scenario type (or of ``types``), indices ``first_index ...``.

    Route ids (``type_index * 10000 + k``) are stable across calls and unique across the suite; seeds are
    ``base_seed + type_index * 1000 + k``. A different ``first_index`` (training routes from 0, evaluation routes
    from 500 or 1000) gives routes that share no seed with the first ones of their type.
    """
    if first_index < 0 or first_index + n_routes_per_type > ROUTE_ID_STRIDE:
        raise ValueError(
            f"route indices must lie in [0, {ROUTE_ID_STRIDE}), got {first_index}..{first_index + n_routes_per_type - 1}"
        )
    routes = []
    for type_index, sim_type in enumerate(SCENARIO_TYPES):
        if types is not None and sim_type not in types:
            continue
        for k in range(first_index, first_index + n_routes_per_type):
            routes.append(
                RouteSpec(
                    sim_type, base_seed + SEED_STRIDE * type_index + k, ROUTE_ID_STRIDE * type_index + k
                )
            )
    return routes


def make_env(route: RouteSpec) -> SimEnv:
    """The reset environment of a route (same route -> same scenario, vehicle for vehicle)."""
    try:
        cls = SCENARIO_CLASSES[route.sim_type]
    except KeyError:
        raise ValueError(f"unknown sim type {route.sim_type!r}; known: {', '.join(SCENARIO_TYPES)}") from None
    env = cls()
    env.reset(seed=route.seed)
    return env


__all__ = ["SCENARIO_CLASSES", "SCENARIO_TYPES", "RouteSpec", "SimEnv", "make_env", "suite"]

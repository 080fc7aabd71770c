"""Closed-loop evaluation cost: the embedded simulator's own work per frame against the planner it evaluates.

A closed-loop route costs, per policy step, one camera render, two physics sub-steps with the traffic's
controllers, the route monitor, and one planner forward. The row compares the simulator's share (render + physics
+ monitor) with the embedded GEMINUS planner's forward at batch 1 (untrained weights: the cost of a forward does
not depend on them) on the same frames. So that every route runs through its whole scenario (an untrained
planner would leave the road within seconds), the rule-based expert drives while the planner shadows it: the
planner plans every frame, timed on its own, and its plan is discarded.
"""

from __future__ import annotations

import statistics
import time
from typing import Any

from moedrive.bench.rows import Log, Row, Settings


class ShadowPlanner:
    """Drives with ``driver`` and plans every frame with ``shadow`` too, timing the shadow alone."""

    needs_image = True
    name = "expert"

    def __init__(self, driver: Any, shadow: Any) -> None:
        self.driver, self.shadow = driver, shadow
        self.shadow_s = 0.0

    def reset(self) -> None:
        self.driver.reset()
        self.shadow.reset()

    def act(self, obs: Any) -> Any:
        t0 = time.perf_counter()
        self.shadow.act(obs)
        self.shadow_s += time.perf_counter() - t0
        return self.driver.act(obs)


def closed_loop_suite(settings: Settings, log: Log) -> list[Row]:
    """Simulator (render + physics + monitor) vs the embedded GEMINUS planner, ms per frame over one route of
    each scenario type (``--quick``: two types)."""
    from moedrive.bench.setups import EMBEDDED, build_policies
    from moedrive.inference import Planner
    from moedrive.sim.closed_loop import run_route
    from moedrive.sim.policies import ExpertPolicy, PlannerPolicy
    from moedrive.sim.scenarios import SCENARIO_TYPES, RouteSpec

    planner = PlannerPolicy(
        Planner(build_policies(EMBEDDED, ["geminus"], settings.seed)["geminus"], EMBEDDED.image_size)
    )
    types = SCENARIO_TYPES[:2] if settings.quick else SCENARIO_TYPES
    sim_s = planner_s = 0.0
    frames = 0
    per_route: list[float] = []
    for i, sim_type in enumerate(types):
        policy = ShadowPlanner(ExpertPolicy(), planner)
        record = run_route(RouteSpec(sim_type, seed=settings.seed, route_id=i), policy)
        timings = record["meta"]["timings_s"]
        route_sim = float(timings["render"]) + float(timings["sim"])
        sim_s, planner_s, frames = (
            sim_s + route_sim,
            planner_s + policy.shadow_s,
            frames + record["meta"]["steps"],
        )
        per_route.append(route_sim / policy.shadow_s)
        log(
            f"closed_loop {sim_type}: {record['meta']['steps']} frames, simulator / planner {per_route[-1]:.2f}"
        )
    quartiles = statistics.quantiles(per_route, n=4) if len(per_route) > 1 else [per_route[0]] * 3
    ratio = sim_s / planner_s
    return [
        Row(
            "closed_loop",
            EMBEDDED.name,
            1,
            "simulator",
            "geminus_planner",
            1e3 * sim_s / frames,
            1e3 * planner_s / frames,
            "ms/frame",
            ratio,
            (quartiles[2] - quartiles[0]) / statistics.median(per_route),
            f"{len(types)} routes, {frames} frames, wall clock; spread over routes",
        )
    ]

"""A scenario family where averaging hurts: the same junction approach under a STOP, a YIELD or a priority sign.

:class:`SimSignedJunction` is highway-env's four-way crossing (the geometry and NPC machinery of
:mod:`moedrive.sim.scenarios.junctions`): the ego comes from the south and goes straight through while traffic
crosses from the west and the east. The seed draws one of three variants, and only a small sign beside the ego's
stop line (plus the line's marking) tells them apart:

* ``stop`` -- a red octagon and a solid stop bar: the ego must come to a full stop (slower than
  :data:`~moedrive.sim.route.STOP_SPEED`, its front within :data:`~moedrive.sim.route.STOP_ZONE` m of the line),
  then cross when clear. Rolling through is a ``stop_infraction`` (penalty 0.8, and the route is no success).
  Cross traffic is light and arrives after a go-through ego would have crossed;
* ``yield`` -- a red-rimmed white triangle and give-way teeth: the crossing traffic has priority; one car from
  each side is timed to reach the ego's path when an ego that does not slow down would (the near lane within
  +-0.25 s, the far lane 0.2-0.6 s after), so an ego that does not give way collides;
* ``priority`` -- a yellow diamond and no line: the crossing traffic (the same draw as ``yield``) is held at its
  own lines (:class:`~moedrive.sim.world.PriorityHold`) until the ego has cleared the junction. An ego that waits
  for it deadlocks (it stands until the route ends as ``Agent got blocked`` or times out).

Always going collides on ``yield`` and runs the stop on ``stop``; always waiting deadlocks on ``priority``; never
stopping is penalised on ``stop``. The privileged expert reads the variant's rule from the route (the kind of its
stop line, or none) and the NPCs' holds.
"""

from __future__ import annotations

import numpy as np
from highway_env.vehicle.objects import Landmark

from moedrive.sim.scenarios.junctions import YieldLine, _IntersectionScenario, flow_schedule
from moedrive.sim.world import (
    ExitCleaner,
    NPCVehicle,
    PriorityHold,
    ScheduledVehicle,
    VehicleSpawner,
    draw_world_polygon,
    lane_rectangle,
)

VARIANTS: tuple[str, ...] = ("stop", "yield", "priority")
"""The three rules of :class:`SimSignedJunction`, drawn equally often from the route's seed."""

SIGN_COLORS: dict[str, tuple[int, int, int]] = {
    "stop": (220, 20, 20),  # red octagon
    "yield": (250, 250, 250),  # white triangle with a red rim
    "priority": (255, 200, 0),  # yellow diamond with a white rim
}
"""The main colour of each variant's sign (what the camera shows of it)."""
SIGN_RIM: dict[str, tuple[int, int, int]] = {
    "stop": (250, 250, 250),
    "yield": (220, 20, 20),
    "priority": (250, 250, 250),
}
SIGN_RADIUS: dict[str, float] = {"stop": 1.8, "yield": 2.4, "priority": 1.9}
"""m, centre to corner: signs 3.6-4.8 m across, 6-8 pixels at the default camera's 0.6 m/px (a triangle fills
less of its circle, so the yield sign is drawn larger)."""
SIGN_RIM_WIDTH = 0.4  # m
SIGN_BACK = 2.5  # m before the stop line, along the approach
SIGN_SIDE = 4.5  # m right of the approach lane's centre (2.5 m beyond the road edge)

EGO_APPROACH = ("o0", "ir0", 0)
WEST_APPROACH, EAST_APPROACH = ("o1", "ir1", 0), ("o3", "ir3", 0)
NEAR_CONFLICT = (109.0, 113.0)
"""(ego route s, west car's distance along its lanes) where the ego's path crosses the west -> east lane."""
FAR_CONFLICT = (113.0, 109.0)
"""(ego route s, east car's distance along its lanes) where the ego's path crosses the east -> west lane."""
GO_SPEED = 8.5  # m/s: the speed of an ego that does not slow down (the cruise speed)
RELEASE_MARGIN = 3.0  # m: held traffic goes once the ego's centre is this far past the far crossing lane


def sign_polygon(variant: str, radius: float) -> np.ndarray:
    """The sign's outline in (along the approach, right of it) metres around its centre."""
    if variant == "stop":
        angles = np.radians(22.5 + 45.0 * np.arange(8))
    elif variant == "yield":
        angles = np.radians([180.0, 60.0, -60.0])  # the apex points back at the approaching ego
    elif variant == "priority":
        angles = np.radians([0.0, 90.0, 180.0, 270.0])
    else:
        raise ValueError(f"unknown sign variant {variant!r}; known: {', '.join(VARIANTS)}")
    return radius * np.stack([np.cos(angles), np.sin(angles)], axis=1)


class JunctionSign(Landmark):
    """The variant's sign beside the end of an approach lane (and, for ``stop``, a solid bar across the line)."""

    def __init__(self, road, lane_index, variant: str) -> None:
        lane = road.network.get_lane(lane_index)
        self.along = lane.length - SIGN_BACK
        super().__init__(road, lane.position(self.along, SIGN_SIDE), lane.heading_at(lane.length))
        sign_polygon(variant, 1.0)  # validates the variant
        self.collidable = False
        self.lane_index = lane_index
        self.variant = variant

    def world_polygon(self, radius: float | None = None) -> np.ndarray:
        """The sign's outline (world points), ``radius`` centre to corner (default: the variant's size)."""
        radius = SIGN_RADIUS[self.variant] if radius is None else radius
        lane = self.road.network.get_lane(self.lane_index)
        return np.array(
            [lane.position(self.along + u, SIGN_SIDE + w) for u, w in sign_polygon(self.variant, radius)]
        )

    def draw(self, surface) -> None:
        draw_world_polygon(surface, self.world_polygon(), SIGN_RIM[self.variant])
        # A triangle's inscribed circle is half its circumradius: its rim is set in twice as far from the corners.
        inner = SIGN_RADIUS[self.variant] - SIGN_RIM_WIDTH * (2.0 if self.variant == "yield" else 1.0)
        draw_world_polygon(surface, self.world_polygon(inner), SIGN_COLORS[self.variant])
        if self.variant == "stop":
            lane = self.road.network.get_lane(self.lane_index)
            half, end = lane.width_at(lane.length) / 2.0, lane.length
            draw_world_polygon(surface, lane_rectangle(lane, end - 0.6, end, -half, half), (250, 250, 250))


class PriorityRelease:
    """Per-sub-step hook: release the held crossing traffic once the ego's centre passes ``release_s``."""

    def __init__(self, holds: list[PriorityHold], release_s: float) -> None:
        self.holds = holds
        self.release_s = release_s
        self.released_at: float | None = None
        self._s: float | None = None

    def __call__(self, env) -> None:
        if self.released_at is not None:
            return
        self._s, _ = env.route.project(env.vehicle.position, hint_s=self._s)
        if self._s >= self.release_s:
            for hold in self.holds:
                hold.released = True
            self.released_at = env.sim_time


class SimSignedJunction(_IntersectionScenario):
    """Traffic sign: the same junction approach under a STOP, a YIELD or a priority sign (see the module docstring)."""

    sim_type = "SimSignedJunction"
    time_limit_s = 30.0
    turns = ("straight",)

    def _build(self) -> None:
        self.make_intersection()
        variant = VARIANTS[self.integers(0, len(VARIANTS))]
        self.add_intersection_ego()
        # When an ego that keeps GO_SPEED reaches each crossing lane (it starts at 7.5 m/s).
        t_near = (NEAR_CONFLICT[0] - self.ego_start + 0.2) / GO_SPEED
        t_far = (FAR_CONFLICT[0] - self.ego_start + 0.2) / GO_SPEED
        holds = {lane: PriorityHold(lane) for lane in (WEST_APPROACH, EAST_APPROACH)}
        lights = holds if variant == "priority" else {}
        if variant == "stop":
            first = (t_far + 2.0, t_far + 6.0)  # light traffic, after a go-through ego has crossed
            headway = (6.0, 12.0)
        else:
            self._timed_car(WEST_APPROACH, "o3", NEAR_CONFLICT[1], t_near + self.uniform(-0.25, 0.25), lights)
            self._timed_car(EAST_APPROACH, "o1", FAR_CONFLICT[1], t_far + self.uniform(0.2, 0.6), lights)
            first = (t_far + 3.0, t_far + 6.0)
            headway = (5.0, 10.0)
        schedule = []
        for lane_index, destination in ((WEST_APPROACH, "o3"), (EAST_APPROACH, "o1")):
            schedule += flow_schedule(
                self, lane_index, destination, self.time_limit_s, headway, (7.5, 9.5), first
            )
        self.hooks.append(VehicleSpawner(schedule, lights=lights))
        self.hooks.append(ExitCleaner({"o0", "o1", "o2", "o3"}, margin=40.0))
        self.road.objects.append(JunctionSign(self.road, EGO_APPROACH, variant))
        if variant == "yield":
            self.road.objects.append(YieldLine(self.road, EGO_APPROACH))
        self.ego_route("straight", None if variant == "priority" else variant, others_min_speed=5.0)
        if variant == "priority":
            self.hooks.append(PriorityRelease(list(holds.values()), FAR_CONFLICT[0] + 2.0 + RELEASE_MARGIN))
        self.params = {"variant": variant, "t_near": t_near}

    def _timed_car(self, lane_index, destination: str, conflict: float, arrival: float, lights: dict) -> None:
        """A crossing car at ``conflict`` metres along its lanes ``arrival`` s from now (placed or scheduled)."""
        speed = self.uniform(7.5, 9.0)
        longitudinal = conflict - speed * arrival
        if longitudinal < 5.0:
            item = ScheduledVehicle((5.0 - longitudinal) / speed, lane_index, speed, destination, 5.0)
            self.hooks.append(VehicleSpawner([item], lights=lights))
            return
        lane = self.road.network.get_lane(lane_index)
        vehicle = NPCVehicle(
            self.road,
            lane.position(longitudinal, 0.0),
            lane.heading_at(longitudinal),
            speed,
            target_speed=speed,
        )
        vehicle.plan_route_to(destination)
        vehicle.lights = lights
        self.road.vehicles.append(vehicle)

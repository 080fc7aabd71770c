"""Scenarios at junctions: an unsignalised intersection, a roundabout and a signalised intersection.

The road networks are highway-env's own: the intersection env's four-way crossing (the horizontal road has
priority; nodes ``o`` outer / ``ir`` inner-right / ``il`` inner-left + corner 0 south, 1 west, 2 north, 3 east)
and the roundabout env's two-lane ring. They are put on a plain ``Road`` (the stock ``RegulatedRoad`` predicts
every vehicle pair each step and does nothing for a non-IDM ego) and populated with scheduled NPC flows.
"""

from __future__ import annotations

import numpy as np
from highway_env.envs.intersection_env import IntersectionEnv
from highway_env.envs.roundabout_env import RoundaboutEnv
from highway_env.road.lane import CircularLane, SineLane
from highway_env.vehicle.objects import Landmark

from moedrive.sim.conventions import LANEFOLLOW, LEFT, RIGHT, STRAIGHT
from moedrive.sim.route import StopLine, build_route, lane_chain_length
from moedrive.sim.scenarios.base import SimEnv
from moedrive.sim.world import (
    ExitCleaner,
    LightClockUpdate,
    NPCVehicle,
    PhaseClock,
    ScheduledVehicle,
    TrafficLight,
    VehicleSpawner,
    draw_world_polygon,
    lane_rectangle,
)

SPAWN_LONGITUDINAL = 40.0
"""Flow vehicles appear this far along the 100 m intersection approaches (about 60 m before the junction, out of
the camera's view) and leave 60 m past it: fewer vehicles alive means faster steps."""

# Ego turn choices from the south approach (corner 0): connector lane end node, exit node, RoadOption.
INTERSECTION_TURNS = {
    "right": ("il3", "o3", RIGHT),
    "straight": ("il2", "o2", STRAIGHT),
    "left": ("il1", "o1", LEFT),
}


class YieldLine(Landmark):
    """White give-way teeth across the end of an approach lane (the ego has no priority here)."""

    def __init__(self, road, lane_index) -> None:
        lane = road.network.get_lane(lane_index)
        super().__init__(road, lane.position(lane.length, 0.0), lane.heading_at(lane.length))
        self.collidable = False
        self.lane_index = lane_index

    def draw(self, surface) -> None:
        lane = self.road.network.get_lane(self.lane_index)
        half, end = lane.width_at(lane.length) / 2.0, lane.length
        for k in range(4):
            lat = -half + (k + 0.5) * 2 * half / 4
            tooth = np.array(
                [
                    lane.position(end - 1.4, lat - 0.4),
                    lane.position(end - 1.4, lat + 0.4),
                    lane.position(end, lat),
                ]
            )
            draw_world_polygon(surface, tooth, (250, 250, 250))
        draw_world_polygon(surface, lane_rectangle(lane, end - 0.3, end, -half, half), (250, 250, 250))


def flow_schedule(
    env: SimEnv,
    lane_index,
    destination: str,
    horizon: float,
    headway: tuple[float, float],
    speed: tuple[float, float],
    first: tuple[float, float],
) -> list[ScheduledVehicle]:
    """Arrival times of one NPC flow (negative times are placed on the lane at reset)."""
    items, t = [], env.uniform(*first)
    while t < horizon:
        items.append(
            ScheduledVehicle(t, lane_index, env.uniform(*speed), destination, longitudinal=SPAWN_LONGITUDINAL)
        )
        t += env.uniform(*headway)
    return items


def place_or_schedule(
    env: SimEnv, items: list[ScheduledVehicle], lights: dict | None = None
) -> list[ScheduledVehicle]:
    """Place flow items with a negative time on their lane as if they had spawned earlier; return the rest."""
    later = []
    for item in items:
        if item.time >= 0.0:
            later.append(item)
            continue
        lane = env.road.network.get_lane(item.lane_index)
        longitudinal = min(SPAWN_LONGITUDINAL - item.time * item.speed, lane.length - 30.0)
        position = lane.position(longitudinal, 0.0)
        if any(np.linalg.norm(v.position - position) < 12.0 for v in env.road.vehicles):
            continue
        vehicle = NPCVehicle(
            env.road, position, lane.heading_at(longitudinal), item.speed, target_speed=item.speed
        )
        vehicle.plan_route_to(item.destination)
        vehicle.lights = lights or {}
        env.road.vehicles.append(vehicle)
    return later


class _IntersectionScenario(SimEnv):
    """The stock intersection's road on a :class:`~moedrive.sim.world.SimRoad`; the ego approaches from the south (corner 0)."""

    cruise_speed = 8.5
    turns: tuple[str, ...] = ("right", "straight", "left")

    def make_intersection(self) -> None:
        IntersectionEnv._make_road(self)  # highway-env's four-way crossing (needs only config and np_random)
        self.make_road_from(self.road.network)

    def ego_route(self, turn: str, stop_kind: str | None, light=None, others_min_speed: float = 0.0) -> None:
        """The ego's route from the south approach through ``turn``; a stop line of ``stop_kind`` at the end of the
        approach (``None``: no line, the ego has the right of way)."""
        connector_end, exit_node, command = INTERSECTION_TURNS[turn]
        lanes = [("o0", "ir0", 0), ("ir0", connector_end, 0), (connector_end, exit_node, 0)]
        starts = lane_chain_length(self.road.network, lanes)
        stops = []
        if stop_kind is not None:
            stops.append(
                StopLine(
                    starts[1],
                    stop_kind,
                    light=light,
                    conflict_end_s=starts[2],
                    others_min_speed=others_min_speed,
                )
            )
        self.route = build_route(
            self.road.network,
            lanes,
            start_s=self.ego_start,
            goal_s=starts[2] + 30.0,
            turn_commands=[LANEFOLLOW, command, LANEFOLLOW],
            stop_lines=stops,
        )

    def add_intersection_ego(self) -> None:
        self.ego_start = self.uniform(42.0, 58.0)
        self.add_ego(("o0", "ir0", 0), self.ego_start, 7.5)


class SimUnsignalizedIntersection(_IntersectionScenario):
    """Give way: cross, or turn at, an unsignalised junction from the minor road through priority traffic."""

    sim_type = "SimUnsignalizedIntersection"
    time_limit_s = 30.0

    def _build(self) -> None:
        self.make_intersection()
        turn = self.turns[self.integers(0, len(self.turns))]
        self.add_intersection_ego()
        schedule = []
        for lane_index, destination in ((("o1", "ir1", 0), "o3"), (("o3", "ir3", 0), "o1")):
            schedule += flow_schedule(
                self, lane_index, destination, self.time_limit_s, (6.0, 14.0), (7.5, 9.5), (-9.0, 4.0)
            )
        self.hooks.append(VehicleSpawner(place_or_schedule(self, schedule)))
        self.hooks.append(ExitCleaner({"o0", "o1", "o2", "o3"}, margin=40.0))
        self.road.objects.append(YieldLine(self.road, ("o0", "ir0", 0)))
        self.ego_route(turn, "yield")
        self.params = {"turn": turn}


class SimTrafficLight(_IntersectionScenario):
    """Traffic sign: a signalised crossing; lights at every stop line run a two-group phase clock.

    The ego (south approach) goes straight or turns right; cross traffic and the oncoming flow obey the lights.
    """

    sim_type = "SimTrafficLight"
    time_limit_s = 30.0
    turns = ("straight", "straight", "right")

    def _build(self) -> None:
        self.make_intersection()
        clock = PhaseClock(green=6.0, yellow=2.0, all_red=1.5)
        clock.offset = self.uniform(0.0, clock.cycle)
        for corner in range(4):
            self.road.objects.append(
                TrafficLight(self.road, (f"o{corner}", f"ir{corner}", 0), clock, group=corner % 2)
            )
        self.hooks.append(LightClockUpdate())
        lights = {o.approach_lane: o for o in self.road.objects if isinstance(o, TrafficLight)}
        turn = self.turns[self.integers(0, len(self.turns))]
        self.add_intersection_ego()
        schedule = []
        for lane_index, destination in (
            (("o1", "ir1", 0), "o3"),
            (("o3", "ir3", 0), "o1"),
            (("o2", "ir2", 0), "o0"),
        ):
            schedule += flow_schedule(
                self, lane_index, destination, self.time_limit_s, (3.0, 7.0), (7.5, 9.5), (-9.0, 2.0)
            )
        self.hooks.append(VehicleSpawner(place_or_schedule(self, schedule, lights), lights=lights))
        self.hooks.append(ExitCleaner({"o0", "o1", "o2", "o3"}, margin=40.0))
        self.ego_route(turn, "light", light=lights[("o0", "ir0", 0)])
        self.params = {"turn": turn, "clock_offset": clock.offset}


class SimRoundabout(SimEnv):
    """Give way: enter highway-env's roundabout from the south, yield to circulating traffic, take an exit."""

    sim_type = "SimRoundabout"
    time_limit_s = 32.0
    cruise_speed = 9.0
    RING = ("se", "ex", "ee", "nx", "ne", "wx", "we", "sx")
    EXITS = {"right": ("ex", RIGHT), "straight": ("nx", STRAIGHT), "left": ("wx", LEFT)}
    exits = (
        "right",
        "straight",
    )  # the 270-degree left exit makes routes of 30 s and more: left out by default

    def _build(self) -> None:
        RoundaboutEnv._make_road(self)  # highway-env's roundabout (needs only config and np_random)
        net = self.road.network
        self.make_road_from(net)
        for lanes in (to for to_dict in net.graph.values() for to in to_dict.values()):
            for lane in lanes:
                lane.speed_limit = (
                    8.0 if isinstance(lane, CircularLane) else (9.0 if isinstance(lane, SineLane) else 12.0)
                )
        exit_name = self.exits[self.integers(0, len(self.exits))]
        exit_node, command = self.EXITS[exit_name]
        start = self.uniform(88.0, 100.0)
        self.add_ego(("ser", "ses", 0), start, 9.0)

        ring_lanes, node = [], "se"
        while node != exit_node:
            nxt = self.RING[(self.RING.index(node) + 1) % len(self.RING)]
            ring_lanes.append((node, nxt, 1))
            node = nxt
        lanes = [
            ("ser", "ses", 0),
            ("ses", "se", 0),
            *ring_lanes,
            (exit_node, exit_node + "s", 0),
            (exit_node + "s", exit_node + "r", 0),
        ]
        starts = lane_chain_length(net, lanes)
        entry_s = starts[2]
        tags = [LANEFOLLOW, command] + [command] * len(ring_lanes) + [LANEFOLLOW, LANEFOLLOW]
        stop = StopLine(entry_s, "yield", conflict_end_s=entry_s + 14.0)
        self.route = build_route(
            net,
            lanes,
            start_s=start,
            goal_s=starts[-2] + 25.0,
            turn_commands=tags,
            stop_lines=[stop],
            smooth=5,
        )

        # Circulating traffic on the outer lane: some already in the ring, more arriving from the north-west.
        destinations = ("exr", "nxr", "wxr", "sxr")
        for _ in range(self.integers(2, 5)):
            edge = self.RING[self.integers(1, len(self.RING))]
            lane_index = (edge, self.RING[(self.RING.index(edge) + 1) % len(self.RING)], 1)
            lane = net.get_lane(lane_index)
            longitudinal = self.uniform(0.0, lane.length)
            position = lane.position(longitudinal, 0.0)
            if any(np.linalg.norm(v.position - position) < 15.0 for v in self.road.vehicles):
                continue
            speed = self.uniform(6.5, 8.0)
            vehicle = NPCVehicle(
                self.road, position, lane.heading_at(longitudinal), speed, target_speed=speed
            )
            vehicle.plan_route_to(destinations[self.integers(0, 4)])
            self.road.vehicles.append(vehicle)
        schedule = []
        t = self.uniform(0.0, 3.0)
        while t < self.time_limit_s:
            schedule.append(
                ScheduledVehicle(
                    t, ("ne", "wx", 1), self.uniform(6.5, 8.0), destinations[self.integers(0, 3)]
                )
            )
            t += self.uniform(1.8, 4.0)
        self.hooks.append(VehicleSpawner(schedule))
        self.hooks.append(ExitCleaner({"exr", "nxr", "wxr", "sxr"}, margin=80.0))
        self.road.objects.append(YieldLine(self.road, ("ses", "se", 0)))
        self.params = {"exit": exit_name}

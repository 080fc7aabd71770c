"""World objects and actors the embedded scenarios add to highway-env.

highway-env has no traffic lights, signs or pedestrians. Here they are small classes:

* :class:`PhaseClock` and :class:`TrafficLight` (a ``Landmark``: drawn, never collided with) at a stop line;
* :class:`SpeedLimitZone`, the visible marker of a lower speed limit (sign squares + red kerb strips);
* :class:`StaticObstacle` (a standing blocker), :class:`Pedestrian` (a small slow crossing object);
* NPC behaviours on top of highway-env's IDM: obeying lights, a leader that brakes hard, a vehicle that cuts in;
* triggers and spawners as small callable classes (not lambdas: ``copy.deepcopy(env)`` would keep lambdas
  bound to the original env).

Objects that draw themselves implement ``draw(surface)``; the camera calls it instead of highway-env's default.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pygame
from highway_env.road.lane import AbstractLane
from highway_env.road.road import Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Landmark, Obstacle

GREEN, YELLOW, RED = "green", "yellow", "red"
LIGHT_COLORS: dict[str, tuple[int, int, int]] = {
    GREEN: (0, 230, 60),
    YELLOW: (255, 210, 0),
    RED: (235, 20, 20),
}
LIGHT_CODES: dict[str, int] = {GREEN: 0, YELLOW: 1, RED: 2}
"""Integer codes of light states as written into annotations (``light_state``; -1 = no light ahead)."""


def idm_acceleration(
    speed: float,
    desired_speed: float,
    gap: float | None = None,
    closing_speed: float = 0.0,
    *,
    max_accel: float = 3.0,
    comfort_decel: float = 3.0,
    time_headway: float = 1.5,
    min_gap: float = 3.0,
    delta: float = 4.0,
) -> float:
    """Intelligent Driver Model acceleration; ``gap`` is bumper to bumper (m), ``closing_speed`` = v - v_leader."""
    desired_speed = max(desired_speed, 0.1)
    accel = max_accel * (1.0 - (max(speed, 0.0) / desired_speed) ** delta)
    if gap is not None:
        wanted = min_gap + max(
            0.0, speed * time_headway + speed * closing_speed / (2.0 * math.sqrt(max_accel * comfort_decel))
        )
        accel -= max_accel * (wanted / max(gap, 0.1)) ** 2
    return accel


# ----------------------------------------------------------------------------------------------------------
# Drawing helpers
# ----------------------------------------------------------------------------------------------------------
def draw_world_polygon(surface, points: np.ndarray, color: tuple[int, int, int]) -> None:
    """Fill a polygon given in world coordinates on a highway-env ``WorldSurface``."""
    pixels = [surface.vec2pix(p) for p in points]
    pygame.draw.polygon(surface, color, pixels, 0)


def lane_rectangle(lane: AbstractLane, s0: float, s1: float, lat0: float, lat1: float) -> np.ndarray:
    """Corners (world) of the band of ``lane`` between longitudinal ``s0..s1`` and lateral ``lat0..lat1``."""
    return np.array(
        [lane.position(s0, lat0), lane.position(s1, lat0), lane.position(s1, lat1), lane.position(s0, lat1)]
    )


# ----------------------------------------------------------------------------------------------------------
# Traffic lights
# ----------------------------------------------------------------------------------------------------------
@dataclass
class PhaseClock:
    """Two opposed signal groups: group 0 green, yellow, all red, then group 1 green, yellow, all red, repeat.

    ``offset`` shifts the cycle (seconds) so that a route meets a random phase.
    """

    green: float = 6.0
    yellow: float = 2.0
    all_red: float = 1.5
    offset: float = 0.0

    @property
    def cycle(self) -> float:
        return 2.0 * (self.green + self.yellow + self.all_red)

    def __call__(self, time: float, group: int) -> str:
        half = self.green + self.yellow + self.all_red
        t = (time + self.offset) % self.cycle
        own_start = 0.0 if group == 0 else half
        local = (t - own_start) % self.cycle
        if local < self.green:
            return GREEN
        if local < self.green + self.yellow:
            return YELLOW
        return RED


class TrafficLight(Landmark):
    """A traffic light at the end (stop line) of an approach lane, drawn as a coloured bar across the lane."""

    LENGTH = 1.5
    WIDTH = 4.0

    def __init__(self, road, lane_index, clock: PhaseClock, group: int) -> None:
        lane = road.network.get_lane(lane_index)
        super().__init__(road, lane.position(lane.length, 0.0), lane.heading_at(lane.length))
        self.collidable = False
        self.approach_lane = lane_index
        self.clock = clock
        self.group = group
        self.time = 0.0
        self.WIDTH = lane.width_at(lane.length)

    @property
    def state(self) -> str:
        return self.clock(self.time, self.group)

    def draw(self, surface) -> None:
        lane = self.road.network.get_lane(self.approach_lane)
        half = self.WIDTH / 2.0
        corners = lane_rectangle(lane, lane.length - self.LENGTH, lane.length, -half, half)
        draw_world_polygon(surface, corners, LIGHT_COLORS[self.state])


class PriorityHold:
    """An NPC's give-way line at the end of an approach lane that holds it (state red) until :attr:`released`.

    Put in an NPC's ``lights`` (by approach lane), it makes the NPC stop at the line like a red light and wait
    there until a hook releases it (the ego has the right of way and has cleared the junction). Not drawn. The
    privileged expert knows that a held NPC stops at its line (:func:`moedrive.sim.expert.predict_positions`).
    """

    def __init__(self, lane_index) -> None:
        self.approach_lane = lane_index
        self.released = False

    @property
    def state(self) -> str:
        return GREEN if self.released else RED


class LightClockUpdate:
    """Per-sub-step hook: tell every light the simulation time."""

    def __call__(self, env) -> None:
        for obj in env.road.objects:
            if isinstance(obj, TrafficLight):
                obj.time = env.sim_time


# ----------------------------------------------------------------------------------------------------------
# Speed-limit zone
# ----------------------------------------------------------------------------------------------------------
class SpeedLimitZone(Landmark):
    """Marks a lower speed-limit stretch of road: a red-ringed sign square on both road sides at the zone
    entrance, a grey square at its exit, and red kerb strips along both road edges in between (so the zone stays
    visible in the camera after the sign has passed out of view)."""

    def __init__(self, road, left_lane_index, right_lane_index, limit: float) -> None:
        self.left_lane = road.network.get_lane(left_lane_index)
        self.right_lane = road.network.get_lane(right_lane_index)
        super().__init__(road, self.right_lane.position(0.0, 0.0), self.right_lane.heading_at(0.0))
        self.collidable = False
        self.limit = float(limit)
        self.lane_indices = (left_lane_index, right_lane_index)

    def draw(self, surface) -> None:
        length = self.right_lane.length
        left_edge = -self.left_lane.width_at(0.0) / 2.0
        right_edge = self.right_lane.width_at(0.0) / 2.0
        red, white, grey = (220, 30, 30), (250, 250, 250), (30, 30, 30)
        # Kerb strips inside both road edges.
        draw_world_polygon(
            surface, lane_rectangle(self.left_lane, 0.0, length, left_edge, left_edge + 0.7), red
        )
        draw_world_polygon(
            surface, lane_rectangle(self.right_lane, 0.0, length, right_edge - 0.7, right_edge), red
        )
        # Sign squares beside the road: red ring with white centre at the entrance, dark square at the exit.
        for lane, side in ((self.left_lane, left_edge - 2.2), (self.right_lane, right_edge + 2.2)):
            draw_world_polygon(surface, lane_rectangle(lane, -1.6, 1.6, side - 1.6, side + 1.6), red)
            draw_world_polygon(surface, lane_rectangle(lane, -0.8, 0.8, side - 0.8, side + 0.8), white)
            draw_world_polygon(
                surface, lane_rectangle(lane, length - 1.2, length + 1.2, side - 1.2, side + 1.2), grey
            )


# ----------------------------------------------------------------------------------------------------------
# Static and slow objects
# ----------------------------------------------------------------------------------------------------------
class StaticObstacle(Obstacle):
    """A standing blocker the size of a car (broken-down / parked vehicle); a collision counts as *layout*."""

    LENGTH = 4.5
    WIDTH = 2.0

    def __init__(self, road, position, heading: float = 0.0) -> None:
        super().__init__(road, position, heading, 0.0)
        self.diagonal = float(np.hypot(self.LENGTH, self.WIDTH))

    def draw(self, surface) -> None:
        corners = self.polygon()[:-1]
        draw_world_polygon(surface, corners, (255, 140, 0))
        # A dark cross marks it as a hazard rather than a moving car.
        pixels = [surface.vec2pix(p) for p in corners]
        pygame.draw.line(surface, (40, 40, 40), pixels[0], pixels[2], max(1, surface.pix(0.3)))
        pygame.draw.line(surface, (40, 40, 40), pixels[1], pixels[3], max(1, surface.pix(0.3)))


class Pedestrian(Vehicle):
    """A small, slow object walking straight (no steering) once a trigger gives it a speed."""

    LENGTH = 0.9
    WIDTH = 0.9

    def __init__(self, road, position, heading: float, speed: float = 0.0) -> None:
        super().__init__(road, position, heading, speed)
        self.color = (255, 60, 200)
        self.diagonal = float(np.hypot(self.LENGTH, self.WIDTH))

    def act(self, action=None) -> None:
        self.action = {"steering": 0.0, "acceleration": 0.0}

    def on_state_update(self) -> None:
        # A pedestrian walks across lanes; it needs no lane bookkeeping (and skipping it saves time).
        pass

    def draw(self, surface) -> None:
        center = surface.vec2pix(self.position)
        pygame.draw.circle(surface, self.color, center, max(2, surface.pix(0.8)))


class PedestrianTrigger:
    """Start a pedestrian walking once the ego comes within ``distance`` metres of it."""

    def __init__(self, pedestrian: Pedestrian, distance: float, walk_speed: float) -> None:
        self.pedestrian = pedestrian
        self.distance = distance
        self.walk_speed = walk_speed
        self.fired_at: float | None = None

    def __call__(self, env) -> None:
        if (
            self.fired_at is None
            and np.linalg.norm(env.vehicle.position - self.pedestrian.position) < self.distance
        ):
            self.pedestrian.speed = self.walk_speed
            self.fired_at = env.sim_time


# ----------------------------------------------------------------------------------------------------------
# NPC behaviours
# ----------------------------------------------------------------------------------------------------------
class SimRoad(Road):
    """A ``Road`` whose leader/follower search follows lanes that physically continue each other.

    highway-env's connected-lane search (v1) treats every lane leaving a lane's end *node* as its continuation.
    The intersection env reuses outer node names for both directions, so an NPC leaving the junction "saw" the
    queue on the opposite approach as its leader (and reversed away from it). Here a continuation must start
    where the lane ends, a vehicle with a route only looks along its route, and vehicles crossing a lane are
    not leaders in it (see :attr:`CROSSING_ANGLE`).
    """

    CONTINUITY = 1.5  # m between a lane's end and a follower lane's start
    SEARCH_RADIUS = 80.0  # m: vehicles farther away cannot be an IDM leader or follower that matters
    CROSSING_ANGLE = math.radians(60.0)
    """A moving vehicle heading more than this across a lane is crossing it, not driving in it: traffic with
    the right of way does not slow down for a car that pulls out across its path (it does for one that stands
    in it, or drives along it)."""

    def neighbour_vehicles(self, vehicle, lane_index=None):
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        network = self.network
        lane = network.get_lane(lane_index)
        s = lane.local_coordinates(vehicle.position)[0]
        searched = [(lane, 0.0)]
        if self.neighbour_vehicles_connected_lanes:
            _from, _to, _id = lane_index
            end = lane.position(lane.length, 0.0)
            route = getattr(vehicle, "route", None) or []
            planned = {item[1] for item in route if item[0] == _to}
            for next_to, lanes in network.graph.get(_to, {}).items():
                if planned and next_to not in planned:
                    continue
                for candidate in lanes:
                    if np.linalg.norm(candidate.position(0.0, 0.0) - end) < self.CONTINUITY:
                        searched.append((candidate, lane.length))
            start = lane.position(0.0, 0.0)
            for to_dict in network.graph.values():
                for candidate in to_dict.get(_from, []):
                    if np.linalg.norm(candidate.position(candidate.length, 0.0) - start) < self.CONTINUITY:
                        searched.append((candidate, -candidate.length))
        s_front = s_rear = None
        v_front = v_rear = None
        for other in self.vehicles + self.objects:
            if other is vehicle or isinstance(other, Landmark):
                continue
            dx, dy = other.position[0] - vehicle.position[0], other.position[1] - vehicle.position[1]
            if dx * dx + dy * dy > self.SEARCH_RADIUS**2:
                continue
            for search_lane, offset in searched:
                s_other, lat_other = search_lane.local_coordinates(other.position)
                if not search_lane.on_lane(other.position, s_other, lat_other, margin=1):
                    continue
                if getattr(other, "speed", 0.0) > 1.0:
                    across = abs(
                        math.remainder(other.heading - search_lane.heading_at(s_other), 2.0 * math.pi)
                    )
                    if across > self.CROSSING_ANGLE:
                        break
                s_other += offset
                if s <= s_other and (s_front is None or s_other <= s_front):
                    s_front, v_front = s_other, other
                if s_other < s and (s_rear is None or s_other > s_rear):
                    s_rear, v_rear = s_other, other
                break
        return v_front, v_rear


class NPCVehicle(IDMVehicle):
    """highway-env's IDM/MOBIL vehicle, with lane changes off by default, that stops for red/yellow lights.

    ``lights`` holds lights by approach lane; when the vehicle is on such a lane and the light is red (or
    yellow with room to stop), the stop line acts as a standing obstacle for IDM.

    Its braking for other road users is limited to ``MAX_BRAKING`` (stock IDM brakes up to 6 m/s^2): traffic
    with the right of way does not save an ego that pulls out in front of it, so a policy that does not give
    way, or merges into too small a gap, collides instead of being forgiven.
    """

    COMFORT_ACC_MIN = -4.0
    MAX_BRAKING = 3.5  # m/s^2
    MIN_SPEED = 0.0  # NPCs never reverse

    def __init__(self, road, position, heading: float = 0.0, speed: float = 0.0, **kwargs) -> None:
        kwargs.setdefault("enable_lane_change", False)
        super().__init__(road, position, heading, speed, **kwargs)
        self.lights: dict[tuple[str, str, int], TrafficLight] = {}

    def step(self, dt: float) -> None:
        super().step(dt)
        if self.speed < 0.0:
            self.speed = 0.0

    def on_state_update(self) -> None:
        """Lane bookkeeping restricted to the lanes a lane-following NPC can be on (its road, the roads that
        follow it): the stock version scans every lane of the network each sub-step."""
        if self.road is None:
            return
        network = self.road.network
        _from, _to, _ = self.lane_index
        candidates = network.all_side_lanes(self.lane_index)
        for next_to, lanes in network.graph.get(_to, {}).items():
            candidates += [(_to, next_to, k) for k in range(len(lanes))]
        if self.target_lane_index not in candidates:
            candidates.append(self.target_lane_index)
        self.lane_index = min(
            candidates,
            key=lambda index: network.get_lane(index).distance_with_heading(self.position, self.heading),
        )
        self.lane = network.get_lane(self.lane_index)

    def act(self, action=None) -> None:
        super().act(action)
        if self.crashed:
            return
        self.action["acceleration"] = max(float(self.action["acceleration"]), -self.MAX_BRAKING)
        light = self.lights.get(self.lane_index)
        if light is None or light.state == GREEN:
            return
        s = self.lane.local_coordinates(self.position)[0]
        gap = self.lane.length - s - self.LENGTH / 2.0
        if gap < -0.5:
            return  # already past the line
        if light.state == YELLOW and gap < self.speed**2 / (2.0 * 3.0):
            return  # cannot stop comfortably: clear the junction
        stop = idm_acceleration(self.speed, self.target_speed, gap=max(gap, 0.1), closing_speed=self.speed)
        self.action["acceleration"] = float(
            np.clip(min(self.action["acceleration"], stop), -self.ACC_MAX, self.ACC_MAX)
        )


class HardBrakingLeader(NPCVehicle):
    """An IDM leader that brakes at ``brake_decel`` m/s^2 at ``brake_time`` s until it stands, holds for
    ``hold_s`` s, then drives on with IDM."""

    def __init__(
        self,
        road,
        position,
        heading,
        speed,
        brake_time: float,
        brake_decel: float = 8.0,
        hold_s: float = 1.5,
        **kwargs,
    ) -> None:
        super().__init__(road, position, heading, speed, **kwargs)
        self.brake_time = brake_time
        self.brake_decel = brake_decel
        self.hold_s = hold_s
        self.clock = 0.0
        self.stopped_at: float | None = None

    @property
    def braking(self) -> bool:
        if self.clock < self.brake_time:
            return False
        return self.stopped_at is None or self.clock < self.stopped_at + self.hold_s

    def act(self, action=None) -> None:
        super().act(action)
        if self.braking and not self.crashed:
            self.action["acceleration"] = -min(self.brake_decel, max(self.speed, 0.0) * 20.0)

    def step(self, dt: float) -> None:
        super().step(dt)
        self.clock += dt
        if self.clock >= self.brake_time and self.stopped_at is None and self.speed <= 0.05:
            self.speed = 0.0
            self.stopped_at = self.clock


class CutInVehicle(NPCVehicle):
    """Drives in its own lane until a :class:`CutInTrigger` sends it into the ego lane at a slower speed;
    its braking towards that speed is limited to ``max_decel`` unless a leader forces more."""

    def __init__(self, road, position, heading, speed, max_decel: float = 3.5, **kwargs) -> None:
        super().__init__(road, position, heading, speed, **kwargs)
        self.max_decel = max_decel
        self.cut_in = False

    def act(self, action=None) -> None:
        super().act(action)
        if self.cut_in and not self.crashed:
            front, _ = self.road.neighbour_vehicles(self, self.lane_index)
            if front is None:
                self.action["acceleration"] = max(self.action["acceleration"], -self.max_decel)


class CutInTrigger:
    """Send the cut-in vehicle into ``lane_index`` once it leads the ego by ``lead`` metres (centre to centre)."""

    def __init__(self, vehicle: CutInVehicle, lane_index, lead: float, slow_speed: float) -> None:
        self.vehicle = vehicle
        self.lane_index = lane_index
        self.lead = lead
        self.slow_speed = slow_speed
        self.fired_at: float | None = None

    def __call__(self, env) -> None:
        if self.fired_at is not None:
            return
        ahead = float(env.vehicle.direction @ (self.vehicle.position - env.vehicle.position))
        if ahead >= self.lead:
            self.vehicle.target_lane_index = self.lane_index
            self.vehicle.target_speed = self.slow_speed
            self.vehicle.cut_in = True
            self.fired_at = env.sim_time


@dataclass
class ScheduledVehicle:
    time: float
    lane_index: tuple[str, str, int]
    speed: float
    destination: str | None = None
    longitudinal: float = 0.0


class VehicleSpawner:
    """Adds NPCs at scheduled times, each as soon as its spawn point is free (so a junction sees a steady flow
    with few vehicles alive at once)."""

    def __init__(self, schedule: list[ScheduledVehicle], lights: dict | None = None) -> None:
        self.pending = sorted(schedule, key=lambda item: item.time)
        self.lights = lights or {}

    def __call__(self, env) -> None:
        road = env.road
        while self.pending and self.pending[0].time <= env.sim_time:
            item = self.pending[0]
            lane = road.network.get_lane(item.lane_index)
            position = lane.position(item.longitudinal, 0.0)
            if any(np.linalg.norm(v.position - position) < 12.0 for v in road.vehicles):
                item.time += 0.5  # occupied: try again shortly
                self.pending.sort(key=lambda x: x.time)
                break
            self.pending.pop(0)
            vehicle = NPCVehicle(
                road, position, lane.heading_at(item.longitudinal), item.speed, target_speed=item.speed
            )
            if item.destination is not None:
                vehicle.plan_route_to(item.destination)
            vehicle.lights = self.lights
            road.vehicles.append(vehicle)


class ExitCleaner:
    """Removes NPCs that drive onto the last metres of a lane ending at one of ``exit_nodes``."""

    def __init__(self, exit_nodes: set[str], margin: float = 10.0) -> None:
        self.exit_nodes = set(exit_nodes)
        self.margin = margin

    def __call__(self, env) -> None:
        def leaving(v) -> bool:
            if v is env.vehicle or not isinstance(v, IDMVehicle) or v.lane_index[1] not in self.exit_nodes:
                return False
            return v.lane.local_coordinates(v.position)[0] > v.lane.length - self.margin

        env.road.vehicles = [v for v in env.road.vehicles if not leaving(v)]

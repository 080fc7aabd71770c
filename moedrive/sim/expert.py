"""A privileged rule-based expert that plans 2 s of waypoints for the same PID the learned policy drives with.

Why waypoints: the expert's demonstrations are recorded as the ego's *actual* future positions, driven through
TCP's PID controller and the :mod:`moedrive.sim.control` mapping, i.e. the exact actuation path a learned
policy uses in closed loop. What the expert shows is therefore reachable by the policy.

Each 10 Hz step the expert reads the true world (the env: every vehicle, light and limit) and

1. **lateral plan** -- follows the route's path (its lateral offset zones are the lane changes the route asks
   for: ramp -> main road, around a blocker) but *commits* to each lane change only when an explicit gap check
   on the target lane passes (front gap, rear gap with closing speeds). Until then it holds its lane, and a
   standing blocker simply stops it (MOBIL's incentive never moves a stopped car; the gap check does). The plan
   blends from the ego's current lateral offset into the target over a speed-dependent distance;
2. **longitudinal plan** -- IDM towards a desired speed (cruise speed, the lane speed limits ahead with a
   braking look-ahead, a lateral-acceleration cap on curves), against
   * leaders: objects in the planned corridor now, or predicted to enter it by the time the ego gets there
     (cut-ins, crossing pedestrians, crossing cars);
   * stop lines: a red light, or a yellow one it can stop for, is a standing obstacle at the line; a yield line
     is one until a conflict check passes (the ego's go-plan vs every other vehicle's constant-speed prediction
     along its lanes, with a time margin); then the expert commits and crosses without stopping in the junction;
3. integrates the plan for 2 s and returns the positions at 0.5 / 1.0 / 1.5 / 2.0 s in the ego frame
   (x forward, y right) -- the waypoint format of the policy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.objects import Landmark, Obstacle

from moedrive.sim.conventions import compass_from_heading, world_to_ego
from moedrive.sim.route import STOP_SPEED, STOP_ZONE, OffsetZone, Route, StopLine
from moedrive.sim.world import RED, YELLOW, Pedestrian, PriorityHold, StaticObstacle, idm_acceleration

GIVE_WAY_KINDS = ("yield", "stop")
"""Stop-line kinds the expert gives way at (a stop sign's line after a full stop)."""

WAYPOINT_TIMES = (0.5, 1.0, 1.5, 2.0)
PREDICTION_TIMES = np.arange(0.0, 4.01, 0.5)
YIELD_TIMES = np.arange(0.0, 6.01, 0.25)


@dataclass
class ExpertConfig:
    max_accel: float = 2.5  # m/s^2, the IDM a_max (the PID's throttle gives up to 3)
    comfort_decel: float = 3.0
    time_headway: float = 1.3  # s
    min_gap: float = 3.0  # m, bumper to bumper, to a stopped vehicle
    blocker_gap: float = 9.0  # m, to a standing blocker that may have to be passed (room to steer out)
    passing_gap: float = 1.0  # m, to a blocker the plan already steers around but the ego has not yet cleared
    stop_line_margin: float = 1.0  # m between the front bumper and a stop line
    lateral_accel: float = 2.0  # m/s^2 on curves
    limit_braking: float = 1.5  # m/s^2 used to slow down before a lower limit or a curve
    corridor_margin: float = 0.7  # m added to the half widths when testing "in my path"
    junction_approach_speed: float = 5.0  # m/s reached at a yield line that is not yet cleared
    yield_distance: float = 7.0  # m, closest predicted approach that still counts as a conflict
    yield_time_margin: float = 0.8  # s of slack between the ego's and another vehicle's passage
    go_accel: float = 2.5  # m/s^2 assumed for the ego's go-plan through a junction
    lane_change_min_length: float = 7.0  # m
    lane_change_time: float = 2.2  # s of travel over which a lane change blends
    speed_tolerance: float = 0.0  # m/s the expert may exceed a limit by (0: never)


@dataclass
class ExpertPlan:
    waypoints: np.ndarray  # [4, 2] ego frame (forward, right)
    desired_speed: float
    reason: str  # what constrained the plan most ("free", "leader", "red_light", "yield", ...)
    route_s: float
    info: dict = field(default_factory=dict)


@dataclass
class _Track:
    """An object's predicted positions projected onto the route."""

    obj: object
    s: np.ndarray  # [T] along the route at PREDICTION_TIMES
    lateral: np.ndarray  # [T]
    along_speed: np.ndarray  # [T] velocity along the route
    near: np.ndarray  # [T] bool: close enough to the route to be compared
    half_width: float
    length: float


class RuleExpert:
    """See the module docstring. One instance drives one episode at a time (call :meth:`reset` per route)."""

    name = "rule_expert"

    def __init__(self, config: ExpertConfig | None = None) -> None:
        self.config = config or ExpertConfig()
        self._env = None

    # --- episode state -----------------------------------------------------------------------------------
    def forget_episode(self) -> None:
        """Drop the current episode: the next :meth:`plan` starts a new one (:meth:`reset`), even in the same env."""
        self._env = None

    def reset(self, env) -> None:
        self._env = env
        route: Route = env.route
        self.route = route
        self.s, _ = route.project(env.vehicle.position)
        self.committed_zones: set[int] = set()
        self.committed_yields: set[int] = set()
        self.stopped_at: set[int] = set()  # stop signs' lines the ego has come to a full stop at
        self._curve_speed = self._curve_speeds(route)
        self.cruise_speed = float(getattr(env, "cruise_speed", 10.0))

    def _curve_speeds(self, route: Route) -> np.ndarray:
        heading = np.unwrap(np.arctan2(np.gradient(route.path[:, 1]), np.gradient(route.path[:, 0])))
        ds = np.maximum(np.gradient(route.s), 1e-6)
        curvature = np.abs(np.gradient(heading) / ds)
        curvature = np.convolve(curvature, np.ones(5) / 5.0, mode="same")
        return np.sqrt(self.config.lateral_accel / np.maximum(curvature, 1e-4))

    # --- planning ------------------------------------------------------------------------------------------
    def plan(self, env) -> ExpertPlan:
        if env is not self._env:
            self.reset(env)
        c = self.config
        ego, route = env.vehicle, self.route
        self.s, lateral = route.project(ego.position, hint_s=self.s)
        s, v = self.s, max(float(ego.speed), 0.0)
        tracks = self._tracks(env, s)

        # 1. Lateral: commit to the next lane change when its gap check passes.
        zone_index = self._next_zone()
        blocker_speed = None
        if zone_index is not None:
            zone = route.offset_zones[zone_index]
            if s >= zone.s_start - 8.0:
                safe, blocker_speed = self._lane_change_safe(zone, s, v, tracks)
                if safe:
                    self.committed_zones.add(zone_index)
                    zone_index = self._next_zone()
        lateral_plan = self._lateral_plan(s, lateral, v, zone_index)

        # 2. Longitudinal: desired speed, then IDM against leaders and stop lines.
        desired = self._desired_speed(s, v)
        if blocker_speed is not None and blocker_speed > 1.0:
            desired = min(
                desired, max(2.0, blocker_speed - 2.0)
            )  # fall in behind the car that blocks the change
        heading_error = math.atan2(
            math.sin(ego.heading - route.heading_at(s)), math.cos(ego.heading - route.heading_at(s))
        )
        leaders, in_junction = self._leaders(s, v, tracks, lateral_plan, lateral, heading_error)
        stops, stop_reason = self._stop_constraints(env, s, v, tracks)
        if stop_reason == "approach_yield":
            desired = min(desired, self._approach_speed(s))
            stop_reason = None

        s_t, v_t, reason = s, v, "free"
        positions_s = []
        dt = 0.1
        for step in range(1, int(round(WAYPOINT_TIMES[-1] / dt)) + 1):
            t = step * dt
            accel = max(
                idm_acceleration(v_t, desired, max_accel=c.max_accel, comfort_decel=c.comfort_decel),
                -c.comfort_decel,
            )
            for lead_s, lead_v, gap_extra, min_gap, tag in leaders:
                gap = lead_s + lead_v * (t - dt) - s_t - gap_extra
                a = idm_acceleration(
                    v_t,
                    desired,
                    gap,
                    v_t - lead_v,
                    max_accel=c.max_accel,
                    comfort_decel=c.comfort_decel,
                    time_headway=c.time_headway,
                    min_gap=min_gap,
                )
                if a < accel:
                    accel, reason = a, (tag if step == 1 else reason)
            for stop_s in stops:
                gap = stop_s - s_t - ego.LENGTH / 2.0 - c.stop_line_margin
                a = idm_acceleration(
                    v_t,
                    desired,
                    gap,
                    v_t,
                    max_accel=c.max_accel,
                    comfort_decel=c.comfort_decel,
                    time_headway=0.5,
                    min_gap=0.5,
                )
                if a < accel:
                    accel, reason = a, (stop_reason if step == 1 else reason)
            accel = float(np.clip(accel, -8.0, c.max_accel))
            v_next = max(0.0, v_t + accel * dt)
            s_t += 0.5 * (v_t + v_next) * dt
            v_t = v_next
            if any(abs(t - w) < 1e-6 for w in WAYPOINT_TIMES):
                positions_s.append(s_t)
        world = np.array([route.point_with_offset(x, lateral_plan(x)) for x in positions_s])
        waypoints = world_to_ego(world, ego.position, compass_from_heading(ego.heading))
        return ExpertPlan(
            waypoints=waypoints.astype(np.float32),
            desired_speed=float(desired),
            reason=reason,
            route_s=float(s),
            info={"in_junction": in_junction, "zones_committed": sorted(self.committed_zones)},
        )

    # --- world model ---------------------------------------------------------------------------------------
    def _tracks(self, env, s: float) -> list[_Track]:
        ego, route = env.vehicle, self.route
        tracks = []
        for obj in list(env.road.vehicles) + list(env.road.objects):
            if obj is ego or isinstance(obj, Landmark) or not getattr(obj, "collidable", True):
                continue
            if np.linalg.norm(obj.position - ego.position) > 110.0:
                continue
            points = predict_positions(obj, PREDICTION_TIMES, stop_at_holds=True)
            ps, lat, dist = route.project_many(points, s - 40.0, s + 110.0)
            near = dist < 12.0
            heading = route.directions_at(ps)
            velocity = np.gradient(points, PREDICTION_TIMES, axis=0)
            along = (velocity * heading).sum(axis=1)
            tracks.append(
                _Track(
                    obj,
                    ps,
                    lat,
                    along,
                    near,
                    float(getattr(obj, "WIDTH", 2.0)) / 2.0,
                    float(getattr(obj, "LENGTH", 5.0)),
                )
            )
        return tracks

    def _next_zone(self) -> int | None:
        for k in range(len(self.route.offset_zones)):
            if k not in self.committed_zones:
                return k
        return None

    def _lateral_plan(self, s: float, lateral: float, v: float, zone_index: int | None):
        """d(s): the lateral offset (from the route base) the plan drives at arc length s."""
        route, c = self.route, self.config
        hold_from = route.offset_zones[zone_index].s_start if zone_index is not None else math.inf

        def target(x: float) -> float:
            return route.offset_at(min(x, hold_from))

        start_error = lateral - target(s)
        blend = max(c.lane_change_min_length, c.lane_change_time * v)

        def plan(x: float) -> float:
            u = min(max((x - s) / blend, 0.0), 1.0)
            return target(x) + start_error * 0.5 * (1.0 + math.cos(math.pi * u))

        return plan

    def _desired_speed(self, s: float, v: float) -> float:
        c, route = self.config, self.route
        desired = min(self.cruise_speed, route.speed_limit_at(s) + c.speed_tolerance)
        lo = int(np.searchsorted(route.s, s))
        hi = int(np.searchsorted(route.s, s + 60.0))
        if hi > lo:
            ahead = np.maximum(route.s[lo:hi] - s - 1.0, 0.0)
            caps = np.minimum(route.speed_limits[lo:hi] + c.speed_tolerance, self._curve_speed[lo:hi])
            desired = min(desired, float(np.min(np.sqrt(caps**2 + 2.0 * c.limit_braking * ahead))))
        return max(desired, 0.5)

    def _approach_speed(self, s: float) -> float:
        c = self.config
        for k, stop in enumerate(self.route.stop_lines):
            if stop.kind in GIVE_WAY_KINDS and k not in self.committed_yields and stop.s > s:
                return math.sqrt(
                    c.junction_approach_speed**2 + 2.0 * c.limit_braking * max(stop.s - s - 6.0, 0.0)
                )
        return math.inf

    def _in_junction(self, s: float) -> bool:
        for k, stop in enumerate(self.route.stop_lines):
            if (
                stop.kind in GIVE_WAY_KINDS
                and k in self.committed_yields
                and s < (stop.conflict_end_s or stop.s) + 6.0
            ):
                return True
        return False

    def _leaders(
        self, s: float, v: float, tracks: list[_Track], lateral_plan, lateral: float, heading_error: float
    ) -> tuple[list, bool]:
        """Objects to keep a gap to: (s, along speed, centre-to-bumper offset, min gap, tag).

        A standing blocker the plan already steers around stays a leader (with a small gap) until the ego's
        own lateral position, extrapolated along its heading, clears it: the plan moves sideways faster than
        the car does.
        """
        c = self.config
        ego_half_width, ego_length = 1.0, 5.0
        in_junction = self._in_junction(s)
        leaders = []
        for track in tracks:
            width = ego_half_width + track.half_width + c.corridor_margin
            offset = (ego_length + track.length) / 2.0
            static = isinstance(track.obj, StaticObstacle)
            min_gap = c.blocker_gap if static else c.min_gap
            plan_lat = np.array([lateral_plan(x) for x in track.s])
            in_path = (
                track.near
                & (np.abs(track.lateral - plan_lat) < width)
                & (track.s > s + 0.5)
                & (track.s < s + 90.0)
            )
            if in_path[0]:
                leaders.append(
                    (
                        float(track.s[0]),
                        max(float(track.along_speed[0]), 0.0),
                        offset,
                        min_gap,
                        "blocker" if static else "leader",
                    )
                )
                continue
            if static and track.s[0] > s and abs(track.lateral[0] - lateral) < width + 2.0:
                # Will the ego's near front corner, carried along its heading, pass beside the blocker's edge?
                reach = max(track.s[0] - s - offset, 0.0)
                side = 1.0 if plan_lat[0] > track.lateral[0] else -1.0  # +1: passing on its right
                corner = (
                    lateral
                    + (ego_length / 2.0) * math.sin(heading_error)
                    - side * ego_half_width * math.cos(heading_error)
                )
                corner += math.sin(heading_error) * reach
                clearance = side * (corner - track.lateral[0]) - track.half_width
                if clearance < 0.3:
                    leaders.append((float(track.s[0]), 0.0, offset, c.passing_gap, "passing"))
                    continue
            if in_junction and not isinstance(track.obj, Pedestrian):
                continue  # committed: clear the junction rather than stop in it
            for k in np.flatnonzero(in_path):
                arrival = max(0.0, track.s[k] - s - offset) / max(v, 3.0)
                if PREDICTION_TIMES[k] <= arrival + 1.0:
                    tag = "pedestrian" if isinstance(track.obj, Pedestrian) else "crossing"
                    leaders.append(
                        (float(track.s[k]), max(float(track.along_speed[k]), 0.0), offset, c.min_gap, tag)
                    )
                    break
        return leaders, in_junction

    def _stop_constraints(
        self, env, s: float, v: float, tracks: list[_Track]
    ) -> tuple[list[float], str | None]:
        c = self.config
        front = s + env.vehicle.LENGTH / 2.0
        stops: list[float] = []
        reason = None
        for k, stop in enumerate(self.route.stop_lines):
            if front > stop.s + 0.5:
                if stop.kind in GIVE_WAY_KINDS and front < (stop.conflict_end_s or stop.s):
                    self.committed_yields.add(k)
                continue
            if stop.kind == "stop" and k not in self.stopped_at:
                # A stop sign: stand at the line (front in the zone, below the stop speed) before giving way.
                if v < 0.5 * STOP_SPEED and stop.s - STOP_ZONE + 1.0 <= front:
                    self.stopped_at.add(k)
                elif stop.s - front <= 45.0:
                    stops.append(stop.s)
                    reason = reason or "stop_sign"
                    continue
            if stop.kind == "light":
                state = stop.light.state
                gap = stop.s - front - c.stop_line_margin
                if state == RED or (state == YELLOW and gap > v * v / (2.0 * 4.0) + 1.0):
                    stops.append(stop.s)
                    reason = "red_light" if state == RED else "yellow_light"
            elif stop.kind in GIVE_WAY_KINDS and k not in self.committed_yields:
                if stop.s - front > 45.0:
                    continue
                if self._junction_clear(env, stop, s, v, tracks):
                    if stop.s - front < 4.0:
                        self.committed_yields.add(k)
                    reason = reason or "approach_yield"
                else:
                    stops.append(stop.s)
                    reason = "yield"
        return stops, reason

    def _junction_clear(self, env, stop: StopLine, s: float, v: float, tracks: list[_Track]) -> bool:
        """Would the ego, going now, pass the conflict area with every other vehicle kept at a distance?"""
        c, route = self.config, self.route
        v_cross = min(self.cruise_speed, 8.0)
        t = YIELD_TIMES
        v_go = np.minimum(v + c.go_accel * t, v_cross)
        s_go = s + np.concatenate([[0.0], np.cumsum(0.5 * (v_go[1:] + v_go[:-1]) * np.diff(t))])
        relevant = (s_go > stop.s - 3.0) & (s_go < (stop.conflict_end_s or stop.s) + 8.0)
        if not relevant.any():
            return True
        ego_points = np.array([route.path_point(x) for x in s_go[relevant]])
        ego_times = t[relevant]
        for track in tracks:
            obj = track.obj
            if isinstance(obj, (Obstacle, Pedestrian)):
                continue
            if (
                track.near[0]
                and abs(track.lateral[0] - route.offset_at(track.s[0])) < 2.5
                and track.s[0] < stop.s
                and track.s[0] > s
            ):
                continue  # my own leader on the approach: IDM handles it
            others = predict_positions(obj, t, min_speed=stop.others_min_speed)
            gaps = np.linalg.norm(ego_points[:, None, :] - others[None, :, :], axis=2)
            close_in_time = np.abs(ego_times[:, None] - t[None, :]) <= c.yield_time_margin
            if (gaps[close_in_time] < c.yield_distance).any():
                return False
        return True

    def _lane_change_safe(
        self, zone: OffsetZone, s: float, v: float, tracks: list[_Track]
    ) -> tuple[bool, float | None]:
        """Explicit gap check on the zone's target lane: (safe, speed of the car that blocks it)."""
        ego_length = 5.0
        blocker, blocker_distance = None, math.inf
        for track in tracks:
            if not track.near[0] or abs(track.lateral[0] - zone.offset_to) > 2.3:
                continue
            gap_offset = (ego_length + track.length) / 2.0
            other_v = max(float(track.along_speed[0]), 0.0)
            ahead = track.s[0] - s
            if ahead >= 0.0:
                gap, needed = ahead - gap_offset, 3.0 + 0.8 * v + max(0.0, v - other_v) * 1.5
            else:
                gap, needed = -ahead - gap_offset, 4.0 + 0.5 * other_v + max(0.0, other_v - v) * 2.8
            if gap < needed and abs(ahead) < blocker_distance:
                blocker, blocker_distance = track, abs(ahead)
        if blocker is None:
            return True, None
        return False, max(float(blocker.along_speed[0]), 0.0)


def predict_positions(
    obj, times: np.ndarray, min_speed: float = 0.0, stop_at_holds: bool = False
) -> np.ndarray:
    """Constant-speed prediction ``[T, 2]``: IDM vehicles along their lanes (and into a lane they are changing
    to), anything else in a straight line.

    ``min_speed``: an IDM vehicle is predicted at least this fast (a standing car with the right of way may go).
    ``stop_at_holds``: an NPC held by a :class:`~moedrive.sim.world.PriorityHold` (it gives way to the ego) is
    predicted to stop at its line (privileged knowledge of its rule).
    """
    position = np.asarray(obj.position, dtype=np.float64)
    speed = max(float(getattr(obj, "speed", 0.0)), 0.0)
    if min_speed > 0.0 and isinstance(obj, IDMVehicle):
        speed = max(speed, min_speed)
    if speed < 1e-3 or obj.road is None:
        return np.repeat(position[None], len(times), axis=0)
    if not isinstance(obj, IDMVehicle) or obj.lane is None:
        direction = np.array([math.cos(obj.heading), math.sin(obj.heading)])
        return position + np.asarray(times)[:, None] * speed * direction
    network = obj.road.network
    lane_index = obj.target_lane_index or obj.lane_index
    lane = network.get_lane(lane_index)
    longitudinal, lateral = lane.local_coordinates(position)
    stop_at = math.inf
    hold = getattr(obj, "lights", {}).get(lane_index) if stop_at_holds else None
    if isinstance(hold, PriorityHold) and hold.state == RED:
        stop_at = max(longitudinal, lane.length - float(obj.LENGTH) / 2.0)
    chain = [lane]
    if obj.route:
        rest = list(obj.route)
        for k, item in enumerate(rest):
            if item[:2] == lane_index[:2]:
                rest = rest[k + 1 :]
                break
        previous = lane_index
        for _from, _to, _id in rest:
            if (
                (_from, _to) == previous[:2]
                or _from != previous[1]
                or _to not in network.graph.get(_from, {})
            ):
                continue
            lanes = network.graph[_from][_to]
            if _id is None:
                end = network.get_lane(previous).position(network.get_lane(previous).length, 0.0)
                _id = (
                    previous[2]
                    if previous[2] < len(lanes)
                    else int(np.argmin([np.linalg.norm(x.position(0.0, 0.0) - end) for x in lanes]))
                )
            previous = (_from, _to, _id)
            chain.append(lanes[_id])
    out = np.empty((len(times), 2))
    for k, t in enumerate(times):
        distance = min(longitudinal + speed * t, stop_at)
        for j, segment in enumerate(chain):
            if distance <= segment.length or j == len(chain) - 1:
                out[k] = segment.position(distance, lateral * math.exp(-t / 1.0))
                break
            distance -= segment.length
    return out

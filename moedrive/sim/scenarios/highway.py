"""Scenarios on straight multi-lane roads: merging, cut-in, overtaking, hard braking, pedestrian, speed limit.

Roads run east (+x); lane 0 is the left lane (y = 0), lane 1 the right lane (y = 4). The ego starts in lane 1
unless stated. Every random choice comes from ``self.np_random`` (seeded by ``reset(seed=...)``).
"""

from __future__ import annotations

import numpy as np
from highway_env.road.lane import LineType, SineLane, StraightLane
from highway_env.road.road import RoadNetwork

from moedrive.sim.route import OffsetZone, build_route
from moedrive.sim.scenarios.base import SimEnv
from moedrive.sim.world import (
    CutInTrigger,
    CutInVehicle,
    HardBrakingLeader,
    NPCVehicle,
    Pedestrian,
    PedestrianTrigger,
    SpeedLimitZone,
    StaticObstacle,
)

LANE_WIDTH = StraightLane.DEFAULT_WIDTH
LEFT_LANE, RIGHT_LANE = 0, 1


def straight_network(
    segments: list[tuple[float, float]], start_x: float = 0.0, lanes: int = 2
) -> RoadNetwork:
    """A straight road of consecutive segments ``(length m, speed limit m/s)``; nodes are "n0", "n1", ..."""
    net = RoadNetwork()
    c, s, n = LineType.CONTINUOUS_LINE, LineType.STRIPED, LineType.NONE
    x = start_x
    for k, (length, limit) in enumerate(segments):
        for lane in range(lanes):
            y = lane * LANE_WIDTH
            line_types = (c if lane == 0 else s, c if lane == lanes - 1 else n)
            net.add_lane(
                f"n{k}",
                f"n{k + 1}",
                StraightLane([x, y], [x + length, y], line_types=line_types, speed_limit=limit),
            )
        x += length
    return net


class StraightRoadScenario(SimEnv):
    """Shared set-up: a road made of ``segments``, the ego in lane 1, and helpers to add traffic."""

    cruise_speed: float = 12.0  # the speed the expert drives at when nothing constrains it (m/s)

    def make_road(self, segments: list[tuple[float, float]], start_x: float = 0.0) -> None:
        self.segments = segments
        self.make_road_from(straight_network(segments, start_x))

    def lane_chain(self, lane_id: int) -> list[tuple[str, str, int]]:
        return [(f"n{k}", f"n{k + 1}", lane_id) for k in range(len(self.segments))]

    def lane_at(self, x: float, lane_id: int) -> tuple[tuple[str, str, int], float]:
        """(lane index, longitudinal) of world abscissa ``x`` on lane ``lane_id``."""
        start = self.road.network.get_lane(("n0", "n1", 0)).start[0]
        for k, (length, _) in enumerate(self.segments):
            if x < start + length or k == len(self.segments) - 1:
                return (f"n{k}", f"n{k + 1}", lane_id), x - start
            start += length
        raise AssertionError("unreachable")

    def add_npc(self, x: float, lane_id: int, speed: float, cls=NPCVehicle, **kwargs) -> NPCVehicle:
        lane_index, longitudinal = self.lane_at(x, lane_id)
        lane = self.road.network.get_lane(lane_index)
        vehicle = cls(
            self.road, lane.position(longitudinal, 0.0), lane.heading_at(longitudinal), speed, **kwargs
        )
        vehicle.target_speed = kwargs.get("target_speed", speed)
        self.road.vehicles.append(vehicle)
        return vehicle

    def add_lane_traffic(
        self, lane_id: int, x_front: float, count: int, gap: tuple[float, float], speed: tuple[float, float]
    ) -> None:
        """``count`` NPCs in a lane, the first at ``x_front``, each next one ``gap`` metres further back."""
        x = x_front
        for _ in range(count):
            self.add_npc(x, lane_id, self.uniform(*speed))
            x -= self.uniform(*gap)

    def straight_route(
        self, start_x: float, goal_x: float, lane_id: int = RIGHT_LANE, offset_zones=()
    ) -> None:
        origin = self.road.network.get_lane(("n0", "n1", 0)).start[0]
        self.route = build_route(
            self.road.network,
            self.lane_chain(lane_id),
            start_s=start_x - origin,
            goal_s=goal_x - origin,
            offset_zones=offset_zones,
        )


class SimCutIn(StraightRoadScenario):
    """Merging: a faster car in the left lane cuts in 4-8 m in front of the ego, then slows down."""

    sim_type = "SimCutIn"
    time_limit_s = 25.0
    cruise_speed = 11.0

    def _build(self) -> None:
        self.make_road([(320.0, 16.0)])
        x0 = 10.0
        self.add_ego(("n0", "n1", RIGHT_LANE), x0, 11.0)
        cutter_speed = self.uniform(14.0, 15.5)
        cutter = self.add_npc(
            x0 - self.uniform(4.0, 14.0), LEFT_LANE, cutter_speed, cls=CutInVehicle, max_decel=3.0
        )
        lead, slow = self.uniform(9.0, 13.0), self.uniform(6.0, 9.0)
        self.hooks.append(CutInTrigger(cutter, ("n0", "n1", RIGHT_LANE), lead=lead, slow_speed=slow))
        self.add_lane_traffic(
            LEFT_LANE, x0 - self.uniform(30.0, 45.0), self.integers(0, 3), (25.0, 40.0), (12.0, 14.0)
        )
        self.straight_route(x0, x0 + 170.0)
        self.params = {"cutter_speed": cutter_speed, "lead_m": lead, "slow_speed": slow}


class SimOnRampMerge(StraightRoadScenario):
    """Merging: the ego comes down an on-ramp and must find a gap in the right lane of a two-lane road.

    Built like highway-env's merge env (straight ramp, sine bend, parallel merge lane ending at an obstacle),
    shorter and slower. The route changes to the main road's right lane early on the merge lane.
    """

    sim_type = "SimOnRampMerge"
    time_limit_s = 30.0
    cruise_speed = 12.0

    def _build(self) -> None:
        ramp, bend, merge, after, before = 30.0, 60.0, 70.0, 160.0, 120.0
        net = RoadNetwork()
        c, s, n = LineType.CONTINUOUS_LINE, LineType.STRIPED, LineType.NONE
        xb, xc = ramp + bend, ramp + bend + merge
        for lane in range(2):
            y = lane * LANE_WIDTH
            net.add_lane(
                "a",
                "b",
                StraightLane(
                    [-before, y], [xb, y], line_types=[c, s] if lane == 0 else [n, c], speed_limit=14.0
                ),
            )
            net.add_lane(
                "b",
                "c",
                StraightLane([xb, y], [xc, y], line_types=[c, s] if lane == 0 else [n, s], speed_limit=14.0),
            )
            net.add_lane(
                "c",
                "d",
                StraightLane(
                    [xc, y], [xc + after, y], line_types=[c, s] if lane == 0 else [n, c], speed_limit=14.0
                ),
            )
        amplitude = 3.25
        y_ramp = LANE_WIDTH + 2 * LANE_WIDTH + 2.5  # 14.5 m, as in highway-env's merge env
        ljk = StraightLane([0.0, y_ramp], [ramp, y_ramp], line_types=[c, c], forbidden=True, speed_limit=12.0)
        lkb = SineLane(
            ljk.position(ramp, -amplitude),
            ljk.position(ramp + bend, -amplitude),
            amplitude,
            2 * np.pi / (2 * bend),
            np.pi / 2,
            line_types=[c, c],
            forbidden=True,
            speed_limit=12.0,
        )
        lbc = StraightLane(
            lkb.position(bend, 0.0),
            lkb.position(bend, 0.0) + [merge, 0.0],
            line_types=[n, c],
            forbidden=True,
            speed_limit=14.0,
        )
        net.add_lane("j", "k", ljk)
        net.add_lane("k", "b", lkb)
        net.add_lane("b", "c", lbc)
        self.make_road_from(net)
        self.road.objects.append(StaticObstacle(self.road, lbc.position(merge, 0.0)))

        self.add_ego(("j", "k", 0), 5.0, 10.0)
        # Right-lane traffic timed to pass the merge lane when the ego gets there (~8-9 s).
        x = self.uniform(-15.0, 30.0)
        for _ in range(self.integers(2, 5)):
            self._main_npc(x, 1, self.uniform(11.0, 12.5))
            x -= self.uniform(20.0, 40.0)
        for _ in range(self.integers(0, 3)):
            self._main_npc(self.uniform(-100.0, 60.0), 0, self.uniform(12.0, 13.5))

        lanes = [("j", "k", 0), ("k", "b", 0), ("b", "c", 2)]
        s_b = ljk.length + lkb.length
        zone = OffsetZone(s_b + 8.0, s_b + 33.0, 0.0, -LANE_WIDTH)
        self.route = build_route(net, lanes, start_s=5.0, goal_s=s_b + merge + 35.0, offset_zones=[zone])
        self.route.roads = self.route.roads | {("c", "d"), ("a", "b")}

    def _main_npc(self, x: float, lane_id: int, speed: float) -> None:
        for _from, _to in (("a", "b"), ("b", "c"), ("c", "d")):
            lane = self.road.network.get_lane((_from, _to, lane_id))
            longitudinal = x - lane.start[0]
            if longitudinal < lane.length:
                if any(
                    np.linalg.norm(v.position - lane.position(longitudinal, 0.0)) < 12.0
                    for v in self.road.vehicles
                ):
                    return
                vehicle = NPCVehicle(
                    self.road, lane.position(longitudinal, 0.0), 0.0, speed, target_speed=speed
                )
                self.road.vehicles.append(vehicle)
                return


class SimStaticObstacle(StraightRoadScenario):
    """Overtaking: a broken-down car stands in the ego lane; pass it through the left lane, which has traffic."""

    sim_type = "SimStaticObstacle"
    time_limit_s = 30.0
    cruise_speed = 11.0

    def _build(self) -> None:
        self.make_road([(300.0, 12.0)])
        x0 = 10.0
        self.add_ego(("n0", "n1", RIGHT_LANE), x0, 10.0)
        x_obstacle = x0 + self.uniform(60.0, 80.0)
        lane = self.road.network.get_lane(("n0", "n1", RIGHT_LANE))
        self.road.objects.append(
            StaticObstacle(self.road, lane.position(x_obstacle, 0.0), lane.heading_at(0.0))
        )
        self.add_lane_traffic(
            LEFT_LANE, x0 + self.uniform(-5.0, 35.0), self.integers(1, 4), (30.0, 60.0), (9.0, 11.0)
        )
        zones = [
            OffsetZone(x_obstacle - 38.0, x_obstacle - 23.0, 0.0, -LANE_WIDTH),
            # Back to the right lane only well past the blocker: the PID steers at the ~25 m target point
            # whenever that asks for less steering, so a target in the return zone would pull a late
            # overtaker into the blocker.
            OffsetZone(x_obstacle + 30.0, x_obstacle + 45.0, -LANE_WIDTH, 0.0),
        ]
        self.straight_route(x0, x_obstacle + 68.0, offset_zones=zones)
        self.params = {"obstacle_x": x_obstacle}


class SimSlowLeader(StraightRoadScenario):
    """Overtaking: a very slow car ahead in the ego lane; overtake it through the left lane and stay there."""

    sim_type = "SimSlowLeader"
    time_limit_s = 25.0
    cruise_speed = 12.0

    def _build(self) -> None:
        self.make_road([(320.0, 13.0)])
        x0 = 10.0
        self.add_ego(("n0", "n1", RIGHT_LANE), x0, 11.0)
        leader_speed = self.uniform(2.5, 4.5)
        self.add_npc(x0 + self.uniform(30.0, 45.0), RIGHT_LANE, leader_speed)
        self.add_lane_traffic(
            LEFT_LANE, x0 + self.uniform(-10.0, 30.0), self.integers(0, 3), (25.0, 45.0), (10.0, 12.0)
        )
        change_at = self.uniform(22.0, 32.0)
        zones = [OffsetZone(change_at, change_at + 15.0, 0.0, -LANE_WIDTH)]
        self.straight_route(x0, x0 + 175.0, offset_zones=zones)
        self.params = {"leader_speed": leader_speed}


class SimLeaderHardBrake(StraightRoadScenario):
    """Emergency brake: the car ahead brakes at -8 m/s^2 to a standstill at a random time, then drives on."""

    sim_type = "SimLeaderHardBrake"
    time_limit_s = 25.0
    cruise_speed = 11.0

    def _build(self) -> None:
        self.make_road([(320.0, 14.0)])
        x0 = 10.0
        self.add_ego(("n0", "n1", RIGHT_LANE), x0, 11.0)
        brake_time, hold = self.uniform(2.5, 6.0), self.uniform(1.0, 2.5)
        self.add_npc(
            x0 + self.uniform(26.0, 32.0),
            RIGHT_LANE,
            11.0,
            cls=HardBrakingLeader,
            brake_time=brake_time,
            hold_s=hold,
        )
        self.add_lane_traffic(
            LEFT_LANE, x0 + self.uniform(-20.0, 40.0), self.integers(0, 3), (25.0, 45.0), (11.0, 13.0)
        )
        self.straight_route(x0, x0 + 165.0)
        self.params = {"brake_time": brake_time, "hold_s": hold}


class SimCrossingPedestrian(StraightRoadScenario):
    """Emergency brake: a pedestrian steps onto the road from either side when the ego comes close."""

    sim_type = "SimCrossingPedestrian"
    time_limit_s = 25.0
    cruise_speed = 10.0

    def _build(self) -> None:
        self.make_road([(300.0, 12.0)])
        x0 = 10.0
        self.add_ego(("n0", "n1", RIGHT_LANE), x0, 10.0)
        x_ped = x0 + self.uniform(55.0, 80.0)
        from_right = bool(self.np_random.uniform() < 0.5)
        y = (1.5 * LANE_WIDTH + 1.5) if from_right else (-0.5 * LANE_WIDTH - 1.5)
        heading = -np.pi / 2 if from_right else np.pi / 2
        pedestrian = Pedestrian(self.road, [x_ped, y], heading)
        self.road.vehicles.append(pedestrian)
        distance, walk = self.uniform(24.0, 32.0), self.uniform(1.3, 1.9)
        self.hooks.append(PedestrianTrigger(pedestrian, distance, walk))
        self.straight_route(x0, x0 + 150.0)
        self.params = {
            "pedestrian_x": x_ped,
            "from_right": from_right,
            "trigger_m": distance,
            "walk_speed": walk,
        }


class SimSpeedLimit(StraightRoadScenario):
    """Traffic sign: a zone with a much lower speed limit, marked by signs and red kerb strips."""

    sim_type = "SimSpeedLimit"
    time_limit_s = 28.0
    cruise_speed = 13.0

    def _build(self) -> None:
        zone_start, zone_length, zone_limit = (
            self.uniform(50.0, 65.0),
            self.uniform(40.0, 55.0),
            self.uniform(5.5, 7.5),
        )
        self.make_road([(zone_start, 14.0), (zone_length, zone_limit), (200.0, 14.0)])
        self.road.objects.append(
            SpeedLimitZone(self.road, ("n1", "n2", LEFT_LANE), ("n1", "n2", RIGHT_LANE), zone_limit)
        )
        x0 = 5.0
        self.add_ego(("n0", "n1", RIGHT_LANE), x0, 12.0)
        self.add_lane_traffic(
            LEFT_LANE, x0 + self.uniform(10.0, 60.0), self.integers(0, 3), (25.0, 40.0), (12.0, 13.0)
        )
        self.straight_route(x0, zone_start + zone_length + 30.0)
        self.params = {"zone_start": zone_start, "zone_length": zone_length, "zone_limit": zone_limit}

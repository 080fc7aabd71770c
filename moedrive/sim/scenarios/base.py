"""The benchmark environment every embedded scenario derives from.

:class:`SimEnv` is a highway-env ``AbstractEnv`` set up for closed-loop imitation benchmarking:

* continuous control of a kinematic ego (``ContinuousAction``: acceleration in [-8, 4] m/s^2, steering in
  [-0.6, 0.6] rad), 20 Hz simulation, 10 Hz policy (two sub-steps per ``step``);
* no observation computation (the camera renders separately; highway-env's Kinematics observation costs more
  than the physics) and rewards overridden to zero (the built-in ones crash with continuous actions);
* a list of per-sub-step hooks (light clocks, triggers, spawners) that scenarios fill;
* the ego never reverses (braking stops at standstill), and the first collision of the ego is classified
  (vehicle / pedestrian / layout) and timed.

A scenario subclass implements :meth:`_build` (road, ego, actors, hooks, route) using ``self.np_random`` only,
so the same seed rebuilds the same scenario.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.envs.common.action import action_factory
from highway_env.vehicle.objects import Obstacle

from moedrive.sim.route import Route
from moedrive.sim.world import Pedestrian, SimRoad

EGO_COLOR = (40, 210, 40)
ACCELERATION_RANGE = (-8.0, 4.0)
STEERING_RANGE = (-0.6, 0.6)
SIMULATION_FREQUENCY = 20
POLICY_FREQUENCY = 10


class NullObservation:
    """An observation type that computes nothing (the benchmark renders its own camera)."""

    def __init__(self, env: AbstractEnv) -> None:
        self.env = env

    def space(self) -> spaces.Space:
        return spaces.Box(0.0, 1.0, shape=(1,), dtype=np.float32)

    def observe(self) -> np.ndarray:
        return np.zeros(1, dtype=np.float32)


@dataclass
class Collision:
    kind: str  # "vehicle" | "pedestrian" | "layout"
    time: float
    other: str  # class name of what was hit
    position: tuple[float, float]


class SimEnv(AbstractEnv):
    """Base of the embedded scenarios (see the module docstring)."""

    sim_type: ClassVar[str] = "SimBase"
    time_limit_s: ClassVar[float] = 25.0

    route: Route
    hooks: list
    sim_time: float
    collision: Collision | None
    params: dict[str, Any]

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update(
            {
                "action": {
                    "type": "ContinuousAction",
                    "acceleration_range": ACCELERATION_RANGE,
                    "steering_range": STEERING_RANGE,
                    "longitudinal": True,
                    "lateral": True,
                    "clip": True,
                },
                "simulation_frequency": SIMULATION_FREQUENCY,
                "policy_frequency": POLICY_FREQUENCY,
                "neighbour_vehicles_connected_lanes": True,
                "offscreen_rendering": True,
            }
        )
        return config

    # --- highway-env plumbing -------------------------------------------------------------------------------
    def define_spaces(self) -> None:
        self.observation_type = NullObservation(self)
        self.action_type = action_factory(self, self.config["action"])
        self.observation_space = self.observation_type.space()
        self.action_space = self.action_type.space()

    def _reward(self, action) -> float:
        return 0.0

    def _rewards(self, action) -> dict[str, float]:
        return {}

    def _info(self, obs, action=None) -> dict:
        return {"crashed": bool(self.vehicle.crashed) if self.vehicle else False}

    def _is_terminated(self) -> bool:
        return bool(self.vehicle.crashed)

    def _is_truncated(self) -> bool:
        return False

    def _reset(self) -> None:
        self.hooks = []
        self.sim_time = 0.0
        self.collision = None
        self.params = {}
        self._commanded_acceleration = 0.0
        self._build()
        self.vehicle.color = EGO_COLOR
        self.vehicle.MIN_SPEED = 0.0

    def _build(self) -> None:
        raise NotImplementedError

    def _simulate(self, action=None) -> None:
        frames = int(self.config["simulation_frequency"] // self.config["policy_frequency"])
        dt = 1.0 / self.config["simulation_frequency"]
        ego = self.vehicle
        if action is not None:
            self.action_type.act(action)
            self._commanded_acceleration = float(ego.action["acceleration"])
        for _ in range(frames):
            for hook in self.hooks:
                hook(self)
            if not ego.crashed:
                # No reverse gear: braking brings the ego to a standstill and no further.
                ego.action["acceleration"] = max(self._commanded_acceleration, -max(ego.speed, 0.0) / dt)
            self.road.act()
            self.road.step(dt)
            if ego.speed < 0.0 and not ego.crashed:
                ego.speed = 0.0
            self.steps += 1
            self.sim_time += dt
            if ego.crashed and self.collision is None:
                self.collision = self._classify_collision()

    def _classify_collision(self) -> Collision:
        ego = self.vehicle
        candidates = [v for v in self.road.vehicles if v is not ego and v.crashed]
        candidates += [o for o in self.road.objects if isinstance(o, Obstacle) and o.crashed]
        if not candidates:
            candidates = [o for o in self.road.vehicles + self.road.objects if o is not ego and o.collidable]
        other = min(candidates, key=lambda o: float(np.linalg.norm(o.position - ego.position)))
        if isinstance(other, Pedestrian):
            kind = "pedestrian"
        elif isinstance(other, Obstacle):
            kind = "layout"
        else:
            kind = "vehicle"
        return Collision(
            kind, round(self.sim_time, 3), type(other).__name__, tuple(float(x) for x in ego.position)
        )

    # --- helpers for scenarios ------------------------------------------------------------------------------
    def uniform(self, low: float, high: float) -> float:
        return float(self.np_random.uniform(low, high))

    def integers(self, low: int, high: int) -> int:
        """An integer in [low, high)."""
        return int(self.np_random.integers(low, high))

    def make_road_from(self, network) -> None:
        """Put ``network`` on a :class:`~moedrive.sim.world.SimRoad` seeded with this env's generator."""
        self.road = SimRoad(
            network=network,
            np_random=self.np_random,
            record_history=False,
            neighbour_vehicles_connected_lanes=True,
        )

    def add_ego(self, lane_index, longitudinal: float, speed: float):
        lane = self.road.network.get_lane(lane_index)
        ego = self.action_type.vehicle_class(
            self.road, lane.position(longitudinal, 0.0), lane.heading_at(longitudinal), speed
        )
        self.road.vehicles.insert(0, ego)
        self.vehicle = ego
        return ego

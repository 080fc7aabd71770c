"""The pieces of the CARLA leaderboard an agent touches, with stand-ins when CARLA / the leaderboard are absent.

Inside a Bench2Drive evaluation, :data:`AutonomousAgent` and :data:`Track` are the leaderboard's own
(``leaderboard.autoagents.autonomous_agent``) and :func:`make_control` returns a ``carla.VehicleControl``. Without
them (unit tests, machines without CARLA) :class:`StandInAutonomousAgent` provides the same method surface --
``__init__(carla_host, carla_port, debug)``, ``setup``, ``sensors``, ``run_step``, ``destroy``, ``__call__``,
``set_global_plan``, ``get_ros_version`` and the ``track`` / ``_global_plan`` / ``_global_plan_world_coord``
attributes -- and :func:`make_control` returns a :class:`VehicleControl` dataclass with the same fields.

Differences of the stand-in (it cannot do what needs a simulator): ``set_global_plan`` keeps the plan as given
(the leaderboard downsamples it with ``downsample_route(plan, 50)`` first), ``__call__`` has no sensor interface
and must be given the sensor data, and there is no hero actor (``get_metric_info`` is absent).

Nothing here imports ``carla`` at module import time.
"""

from __future__ import annotations

import enum
import importlib
from dataclasses import dataclass
from typing import Any


class StandInTrack(enum.Enum):
    """The leaderboard's ``Track`` values."""

    SENSORS = "SENSORS"
    MAP = "MAP"
    SENSORS_QUALIFIER = "SENSORS_QUALIFIER"
    MAP_QUALIFIER = "MAP_QUALIFIER"


class StandInAutonomousAgent:
    """Local stand-in for ``leaderboard.autoagents.autonomous_agent.AutonomousAgent`` (see the module docstring)."""

    def __init__(self, carla_host: str = "localhost", carla_port: int = 2000, debug: bool = False) -> None:
        self.track = StandInTrack.SENSORS
        self._global_plan: list[tuple[Any, Any]] | None = None
        self._global_plan_world_coord: list[tuple[Any, Any]] | None = None
        self.wallclock_t0 = None

    def setup(self, path_to_conf_file: str) -> None:
        pass

    def sensors(self) -> list[dict[str, Any]]:
        return []

    def run_step(self, input_data: dict[str, Any], timestamp: float) -> Any:
        return make_control(0.0, 0.0, 0.0)

    def destroy(self) -> None:
        pass

    def __call__(self, input_data: dict[str, Any] | None = None, timestamp: float = 0.0) -> Any:
        if input_data is None:
            raise RuntimeError(
                "the stand-in agent has no sensor interface: call agent(input_data, timestamp)"
            )
        control = self.run_step(input_data, timestamp)
        control.manual_gear_shift = False
        return control

    @staticmethod
    def get_ros_version() -> int:
        return -1

    def set_global_plan(
        self, global_plan_gps: list[tuple[Any, Any]], global_plan_world_coord: list[tuple[Any, Any]]
    ):
        self._global_plan = list(global_plan_gps)
        self._global_plan_world_coord = list(global_plan_world_coord)


def _leaderboard_base() -> tuple[type, type, bool]:
    try:
        module = importlib.import_module("leaderboard.autoagents.autonomous_agent")
        return module.AutonomousAgent, module.Track, True
    except ImportError:  # no leaderboard, or no carla under it (the leaderboard imports carla)
        return StandInAutonomousAgent, StandInTrack, False


AutonomousAgent, Track, HAVE_LEADERBOARD = _leaderboard_base()
"""The leaderboard's base class and Track enum when importable, else the stand-ins."""


@dataclass
class VehicleControl:
    """Stand-in for ``carla.VehicleControl`` (same field names)."""

    throttle: float = 0.0
    steer: float = 0.0
    brake: float = 0.0
    hand_brake: bool = False
    reverse: bool = False
    manual_gear_shift: bool = False
    gear: int = 0


def make_control(throttle: float, steer: float, brake: float) -> Any:
    """A ``carla.VehicleControl`` if ``carla`` is importable, else a :class:`VehicleControl`."""
    try:
        carla = importlib.import_module("carla")
    except ImportError:
        return VehicleControl(throttle=float(throttle), steer=float(steer), brake=float(brake))
    control = carla.VehicleControl()
    control.throttle = float(throttle)
    control.steer = float(steer)
    control.brake = float(brake)
    control.hand_brake = False
    return control

"""Coordinate, heading and command conventions shared by the simulator, its recorder and its policies.

highway-env's world is a screen-like plane: ``x`` grows to the east (screen right), ``y`` grows to the *south*
(screen down), and a heading is measured from ``+x`` towards ``+y``. It is left-handed, exactly like CARLA's
(x forward-east, y right-south). So a positive heading change (and a positive steering angle) turns the vehicle to
its *right*, and the vehicle's right-hand side is the direction ``(-sin h, cos h)``.

Bench2Drive annotations store the ego's world position as-is and a *compass* heading ``theta`` (0 = north =
world ``-y``, growing clockwise). For highway-env that is ``theta = heading + pi/2``. The Bench2Drive reader
turns a world point into the ego frame with ``phi = theta - pi/2`` and
``R = [[cos phi, sin phi], [-sin phi, cos phi]]``: ``local = R (p - p_ego)`` = (forward, right), which with
``phi = heading`` is precisely the projection on (heading direction, right-hand direction). No axis flip is
needed; :func:`moedrive.geometry.world_to_ego` (re-exported here) implements the reader's formula and the tests
pin it on a right turn.
"""

from __future__ import annotations

import math

import numpy as np

from moedrive.geometry import ego_to_world, world_to_ego  # noqa: F401  (the shared transform, re-exported)

# CARLA RoadOption values as Bench2Drive stores them in ``next_command``.
VOID, LEFT, RIGHT, STRAIGHT, LANEFOLLOW, CHANGELANELEFT, CHANGELANERIGHT = -1, 1, 2, 3, 4, 5, 6
COMMAND_NAMES: dict[int, str] = {
    VOID: "VOID",
    LEFT: "LEFT",
    RIGHT: "RIGHT",
    STRAIGHT: "STRAIGHT",
    LANEFOLLOW: "LANEFOLLOW",
    CHANGELANELEFT: "CHANGELANELEFT",
    CHANGELANERIGHT: "CHANGELANERIGHT",
}


def wrap_angle(angle: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def compass_from_heading(heading: float) -> float:
    """highway-env heading (from +x towards +y) -> Bench2Drive compass ``theta`` (0 = north = -y), wrapped."""
    return wrap_angle(heading + math.pi / 2.0)


def heading_from_compass(theta: float) -> float:
    return wrap_angle(theta - math.pi / 2.0)


def right_normal(direction: np.ndarray) -> np.ndarray:
    """The right-hand unit normal of unit direction(s) ``[..., 2]`` in highway-env's (left-handed) plane."""
    direction = np.asarray(direction, dtype=np.float64)
    return np.stack([-direction[..., 1], direction[..., 0]], axis=-1)

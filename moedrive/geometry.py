"""World <-> ego-frame geometry: the one implementation the data reader, the simulator and the CARLA agent share.

CARLA's world (and highway-env's, which the embedded simulator uses) is left-handed: ``x`` east, ``y`` south. A
vehicle's heading is given as Bench2Drive's *compass* ``theta``: 0 facing north (world ``-y``), growing clockwise
(east is ``pi/2``). The ego frame is ``(forward, right)`` in metres. GEMINUS' preprocessing, Bench2DriveZoo's TCP
loader and TCP's agent all use

    phi = theta - pi/2,   R = [[cos phi, sin phi], [-sin phi, cos phi]],   local = R (p - p_ego)

for waypoints and target points, so training labels, recorded clips and closed-loop inputs agree only if every
path computes exactly this. NaN compasses are the caller's business (the CARLA agent maps them to 0 as TCP does;
the data reader counts or refuses them).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike


def world_to_ego(points: ArrayLike, ego_xy: ArrayLike, theta: ArrayLike) -> np.ndarray:
    """World points into the ego frame of a vehicle at ``ego_xy`` with compass heading ``theta``.

    Args:
        points: world ``(x, y)``, shape ``[..., 2]`` (broadcasts against ``ego_xy``).
        ego_xy: ego world position, shape ``[..., 2]``.
        theta: compass heading in rad (0 = north = world -y, clockwise), a scalar or shape ``[...]`` that
            broadcasts against ``points[..., 0]``.

    Returns:
        ``(forward, right)`` in metres, float64, the broadcast shape of ``points`` and ``ego_xy``.
    """
    phi = np.asarray(theta, dtype=np.float64) - math.pi / 2
    cos, sin = np.cos(phi), np.sin(phi)
    delta = np.asarray(points, dtype=np.float64) - np.asarray(ego_xy, dtype=np.float64)
    dx, dy = delta[..., 0], delta[..., 1]
    return np.stack([cos * dx + sin * dy, -sin * dx + cos * dy], axis=-1)


def ego_to_world(points: ArrayLike, ego_xy: ArrayLike, theta: ArrayLike) -> np.ndarray:
    """Inverse of :func:`world_to_ego`: ego-frame ``(forward, right)`` points -> world ``(x, y)``."""
    phi = np.asarray(theta, dtype=np.float64) - math.pi / 2
    cos, sin = np.cos(phi), np.sin(phi)
    local = np.asarray(points, dtype=np.float64)
    forward, right = local[..., 0], local[..., 1]
    world = np.stack([cos * forward - sin * right, sin * forward + cos * right], axis=-1)
    return world + np.asarray(ego_xy, dtype=np.float64)

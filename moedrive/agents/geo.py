"""GNSS -> CARLA world coordinates (the world -> ego-frame transform is :func:`moedrive.geometry.world_to_ego`).

CARLA places its towns on a Mercator projection around a geo reference ``(lat_ref, lon_ref)`` (the OpenDRIVE
``geoReference``) with world ``x`` east and world ``y`` *south*. Bench2DriveZoo's TCP agent
(``team_code/tcp_b2d_agent.py``) inverts it with the equatorial earth radius 6378137.0 m::

    s  = cos(lat_ref)
    x  = s * R * pi / 180 * (lon - lon_ref)
    y  = s * R * (ln tan((90 + lat_ref) * pi / 360) - ln tan((90 + lat) * pi / 360))

and finds the reference from the first route point, whose GNSS and world coordinates the leaderboard both gives
(it solves the two equations with ``scipy.optimize.fsolve``; :func:`solve_geo_reference` does the same with a few
Newton steps). Ego position and route points go through the same conversion, so even a slightly wrong reference
only shifts both by the same offset and leaves the ego-frame target point unchanged.

The compass (IMU, radians) is 0 facing north (world ``-y``) and grows clockwise; it can be NaN for a few frames,
which TCP treats as 0 (:func:`clean_compass`). World -> ego is :func:`moedrive.geometry.world_to_ego`
(``phi = compass - pi/2``, ``R = [[cos phi, sin phi], [-sin phi, cos phi]]``, ``local = R (p - p_ego)``), the
same function the training annotations and the embedded simulator use.
"""

from __future__ import annotations

import math

import numpy as np

EARTH_RADIUS_EQUA = 6378137.0
"""CARLA's equatorial earth radius (m), as used by its geolocation and by Bench2DriveZoo's TCP agent."""


def _mercator_y(lat_deg: float) -> float:
    return math.log(math.tan((90.0 + lat_deg) * math.pi / 360.0))


def gps_to_xy(lat: float, lon: float, lat_ref: float = 0.0, lon_ref: float = 0.0) -> np.ndarray:
    """GNSS latitude/longitude (degrees) -> CARLA world ``(x, y)`` in metres (x east, y south)."""
    scale = math.cos(lat_ref * math.pi / 180.0)
    x = scale * EARTH_RADIUS_EQUA * math.pi / 180.0 * (lon - lon_ref)
    y = scale * EARTH_RADIUS_EQUA * (_mercator_y(lat_ref) - _mercator_y(lat))
    return np.array([x, y], dtype=np.float64)


def solve_geo_reference(
    lat: float, lon: float, x: float, y: float, iterations: int = 50
) -> tuple[float, float]:
    """The ``(lat_ref, lon_ref)`` for which :func:`gps_to_xy` maps ``(lat, lon)`` to world ``(x, y)``.

    ``lat_ref`` solves ``cos(lat_ref) R (M(lat_ref) - M(lat)) = y`` (Newton's method from ``lat``; the left side
    is monotonic there); ``lon_ref`` then follows in closed form.

    Raises:
        ValueError: the iteration does not converge (non-finite inputs or points beyond the projection).
    """
    values = (lat, lon, x, y)
    if not all(math.isfinite(float(v)) for v in values):
        raise ValueError(f"geo reference needs finite lat, lon, x, y; got {values!r}")
    k = math.pi / 180.0
    m_lat = _mercator_y(lat)
    ref = float(lat)
    for _ in range(iterations):
        c = math.cos(ref * k)
        f = c * EARTH_RADIUS_EQUA * (_mercator_y(ref) - m_lat) - y
        # d/dref [cos(ref) (M(ref) - M(lat))] = -sin(ref) k (M(ref) - M(lat)) + cos(ref) * k / cos(ref)
        df = EARTH_RADIUS_EQUA * k * (1.0 - math.sin(ref * k) * (_mercator_y(ref) - m_lat))
        step = f / df
        ref -= step
        if not math.isfinite(ref) or abs(ref) >= 90.0:
            break
        if abs(step) < 1e-12:
            lon_ref = lon - x / (math.cos(ref * k) * EARTH_RADIUS_EQUA * k)
            return ref, lon_ref
    raise ValueError(f"geo reference did not converge for lat={lat!r} lon={lon!r} x={x!r} y={y!r}")


def clean_compass(compass: float) -> float:
    """The IMU compass with NaN replaced by 0.0 (CARLA's IMU sends NaN for a few frames; TCP does the same)."""
    compass = float(compass)
    return 0.0 if math.isnan(compass) else compass

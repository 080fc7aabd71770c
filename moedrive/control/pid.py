"""TCP's trajectory PID controller: waypoints (ego frame, x forward, y right) -> throttle, brake, steer.

The constants are Transfuser's/TCP's, as the GEMINUS paper uses them (Bench2Drive spec, section 4).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np


class PID:
    """``KP e + KI mean(last n errors) + KD (e_t - e_{t-1})``, with a sliding integral window."""

    def __init__(self, kp: float, ki: float, kd: float, window: int = 40) -> None:
        self.kp, self.ki, self.kd = kp, ki, kd
        self._errors: deque[float] = deque([0.0] * window, maxlen=window)

    def step(self, error: float) -> float:
        self._errors.append(float(error))
        integral = float(np.mean(self._errors))
        derivative = self._errors[-1] - self._errors[-2]
        return self.kp * error + self.ki * integral + self.kd * derivative

    def reset(self) -> None:
        window = self._errors.maxlen or 1
        self._errors = deque([0.0] * window, maxlen=window)


@dataclass
class PIDControllerConfig:
    turn_kp: float = 0.75
    turn_ki: float = 0.75
    turn_kd: float = 0.3
    turn_window: int = 40
    speed_kp: float = 5.0
    speed_ki: float = 0.5
    speed_kd: float = 1.0
    speed_window: int = 40
    aim_dist: float = 4.0  # m
    waypoint_dt: float = 0.5  # s between waypoints
    brake_speed: float = 0.4  # m/s: brake below this desired speed
    brake_ratio: float = 1.1  # brake when speed / desired_speed exceeds this
    clip_delta: float = 0.25  # m/s: largest speed error the throttle PID sees
    max_throttle: float = 0.75
    angle_thresh: float = 0.3  # use the target point when it disagrees this much with the last segment ...
    dist_thresh: float = 10.0  # ... and lies closer than this (m, forward)


@dataclass
class Control:
    throttle: float
    brake: float
    steer: float
    desired_speed: float
    aim: tuple[float, float]
    used_target: bool


def heading_angle(point: np.ndarray) -> float:
    """Normalised angle of a point (forward, right): 0 straight ahead, +1 at 90 degrees to the right."""
    forward, right = float(point[0]), float(point[1])
    return math.degrees(math.pi / 2 - math.atan2(forward, right)) / 90.0


class PIDController:
    """Stateful controller: one instance per episode (its PIDs integrate over time)."""

    def __init__(self, config: PIDControllerConfig | None = None) -> None:
        self.config = config or PIDControllerConfig()
        c = self.config
        self.turn = PID(c.turn_kp, c.turn_ki, c.turn_kd, c.turn_window)
        self.speed = PID(c.speed_kp, c.speed_ki, c.speed_kd, c.speed_window)

    def reset(self) -> None:
        self.turn.reset()
        self.speed.reset()

    def control(self, waypoints: np.ndarray, speed: float, target_point: np.ndarray) -> Control:
        """Turn predicted waypoints ``[K, 2]`` (forward, right; metres), the ego speed (m/s) and the target point
        (forward, right) into a control."""
        c = self.config
        wp = np.asarray(waypoints, dtype=np.float64).reshape(-1, 2)
        target = np.asarray(target_point, dtype=np.float64).reshape(2)
        if len(wp) < 2:
            raise ValueError(f"the PID controller needs at least 2 waypoints, got {len(wp)}")

        segments = np.linalg.norm(wp[1:] - wp[:-1], axis=1)
        desired_speed = float(segments.mean() / c.waypoint_dt)

        # Aim at the waypoint starting the pair whose midpoint lies closest to aim_dist (TCP's choice).
        midpoints = np.linalg.norm((wp[1:] + wp[:-1]) / 2.0, axis=1)
        aim = wp[int(np.argmin(np.abs(midpoints - c.aim_dist)))]

        angle = heading_angle(aim)
        angle_last = heading_angle(wp[-1] - wp[-2])
        angle_target = heading_angle(target)
        used_target = abs(angle_target) < abs(angle) or (
            abs(angle_target - angle_last) > c.angle_thresh and target[0] < c.dist_thresh
        )
        steer = float(np.clip(self.turn.step(angle_target if used_target else angle), -1.0, 1.0))

        brake = desired_speed < c.brake_speed or (speed / max(desired_speed, 1e-6)) > c.brake_ratio
        delta = float(np.clip(desired_speed - speed, 0.0, c.clip_delta))
        throttle = float(np.clip(self.speed.step(delta), 0.0, c.max_throttle))
        if brake:
            throttle = 0.0
        return Control(
            throttle=throttle,
            brake=1.0 if brake else 0.0,
            steer=steer,
            desired_speed=desired_speed,
            aim=(float(aim[0]), float(aim[1])),
            used_target=bool(used_target),
        )

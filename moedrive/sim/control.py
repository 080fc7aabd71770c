"""PID control -> highway-env ``ContinuousAction``: the one documented mapping every policy drives through.

TCP's PID controller (:mod:`moedrive.control.pid`) outputs CARLA-style throttle in [0, 0.75], a binary brake
and steer in [-1, 1] (positive = turn right in the ego frame). The embedded ego is a kinematic bicycle driven by
acceleration (m/s^2) and front-wheel angle (rad):

* ``acceleration = 4 * throttle - 8 * brake`` (full brake = -8 m/s^2, about what a CARLA car brakes with;
  throttle 0.75 = +3 m/s^2; coasting keeps the speed: the kinematic model has no drag);
* ``steering = 3.0 * steer`` rad, clipped to the action's steering range (-0.6, 0.6) rad. highway-env's heading
  grows from +x towards +y and its y axis points to the vehicle's right when heading east (the plane is
  left-handed like CARLA's), so a positive angle turns right, the sign the PID means (pinned by a test).
  Why 3: the bicycle model pivots at half the 5 m car length, so a radian of wheel angle curves it about half
  as much as a CARLA car, and TCP's PID (tuned on CARLA, whose steer 1.0 is ~70 degrees) only ever asks for
  the smaller of the aim-point and target-point angles. Measured with the expert over 5 routes per type
  (50 routes): gain 1 -> 44/50 successes (cars swing wide into the oncoming lane after intersection turns,
  up to 2.3 m off the path), gain 2 -> 49/50, gain 3 -> 50/50 with the path error within ~1.5 m at
  junctions and no oscillation on straight roads.

Both ranges are then normalised to [-1, 1], which is what ``ContinuousAction`` consumes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from moedrive.control.pid import Control
from moedrive.sim.scenarios.base import ACCELERATION_RANGE, STEERING_RANGE


@dataclass(frozen=True)
class ControlMapping:
    throttle_gain: float = 4.0  # m/s^2 per unit throttle
    brake_gain: float = 8.0  # m/s^2 per unit brake
    steer_gain: float = 3.0  # rad per unit steer
    acceleration_range: tuple[float, float] = ACCELERATION_RANGE
    steering_range: tuple[float, float] = STEERING_RANGE

    def physical(self, control: Control) -> tuple[float, float]:
        """(acceleration m/s^2, steering rad) before normalisation, clipped to the action ranges."""
        acceleration = self.throttle_gain * control.throttle - self.brake_gain * control.brake
        steering = self.steer_gain * control.steer
        return (
            float(np.clip(acceleration, *self.acceleration_range)),
            float(np.clip(steering, *self.steering_range)),
        )

    def to_action(self, control: Control) -> np.ndarray:
        """The normalised ``[acceleration, steering]`` action in [-1, 1]^2."""
        acceleration, steering = self.physical(control)
        lo, hi = self.acceleration_range
        s_lo, s_hi = self.steering_range
        return np.array(
            [2.0 * (acceleration - lo) / (hi - lo) - 1.0, 2.0 * (steering - s_lo) / (s_hi - s_lo) - 1.0],
            dtype=np.float64,
        )

"""TCP's PID controller (moedrive.control.pid) against hand-computed values (Bench2Drive spec, section 4).

Constants (TCP / Bench2DriveZoo ``TCP/config.py``): turn KP 0.75, KI 0.75, KD 0.3; speed KP 5.0, KI 0.5, KD 1.0;
windows of 40 (initialised with zeros); aim_dist 4 m; brake below 0.4 m/s desired or above 1.1 x desired; throttle
input clipped to [0, 0.25] m/s, output to [0, 0.75]; target override at |angle change| > 0.3 within 10 m.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from moedrive.control import PID, PIDController, PIDControllerConfig
from moedrive.control.pid import heading_angle

STRAIGHT = np.array([[2.0, 0.0], [4.0, 0.0], [6.0, 0.0], [8.0, 0.0]])
RIGHT_TURN = np.array([[2.0, 0.5], [4.0, 1.5], [6.0, 3.0], [8.0, 5.0]])
FAR_AHEAD = np.array([20.0, 0.0])

TURN_FIRST_STEP = 0.75 + 0.75 / 40 + 0.3  # KP e + KI mean([0] * 39 + [e]) + KD (e - 0), per unit error
SPEED_FIRST_STEP = 5.0 + 0.5 / 40 + 1.0


def test_config_defaults_are_tcps() -> None:
    c = PIDControllerConfig()
    assert (c.turn_kp, c.turn_ki, c.turn_kd, c.turn_window) == (0.75, 0.75, 0.3, 40)
    assert (c.speed_kp, c.speed_ki, c.speed_kd, c.speed_window) == (5.0, 0.5, 1.0, 40)
    assert (c.aim_dist, c.brake_speed, c.brake_ratio, c.clip_delta, c.max_throttle) == (
        4.0,
        0.4,
        1.1,
        0.25,
        0.75,
    )
    assert (c.angle_thresh, c.dist_thresh, c.waypoint_dt) == (0.3, 10.0, 0.5)


def test_heading_angle() -> None:
    assert heading_angle(np.array([5.0, 0.0])) == 0.0  # straight ahead
    assert heading_angle(np.array([0.0, 3.0])) == pytest.approx(1.0)  # 90 degrees right
    assert heading_angle(np.array([0.0, -3.0])) == pytest.approx(-1.0)
    assert heading_angle(np.array([1.0, 1.0])) == pytest.approx(0.5)
    assert heading_angle(np.array([2.0, 0.5])) == pytest.approx(math.degrees(math.atan2(0.5, 2.0)) / 90)


def test_straight_constant_spacing() -> None:
    pid = PIDController()
    out = pid.control(STRAIGHT, speed=3.9, target_point=FAR_AHEAD)
    assert out.desired_speed == pytest.approx(4.0)  # 2 m every 0.5 s
    assert out.steer == 0.0
    assert out.aim == (
        2.0,
        0.0,
    )  # midpoint norms 3, 5, 7: tie |4-3| = |4-5|, the first pair wins (TCP's strict >)
    assert out.used_target is False
    assert out.brake == 0.0
    delta = 0.1  # 4.0 - 3.9, below the 0.25 clip
    assert out.throttle == pytest.approx(delta * SPEED_FIRST_STEP)
    assert out.throttle == pytest.approx(0.60125)


def test_right_turn_first_step() -> None:
    pid = PIDController()
    target = np.array([20.0, 10.0])  # angle 0.295 > aim angle: the aim point is used
    out = pid.control(RIGHT_TURN, speed=5.0, target_point=target)
    # midpoint norms: |(3, 1)| = 3.162, |(5, 2.25)| = 5.483, |(7, 4)| = 8.062 -> aim = first waypoint (2, 0.5)
    assert out.aim == (2.0, 0.5)
    e = math.degrees(math.pi / 2 - math.atan2(2.0, 0.5)) / 90
    assert e == pytest.approx(0.1559582, abs=1e-7)
    assert out.steer == pytest.approx(0.75 * e + 0.75 * (e / 40) + 0.3 * (e - 0.0))
    assert out.steer == pytest.approx(0.1666804, abs=1e-7)
    assert out.steer > 0
    assert out.used_target is False
    desired = (math.hypot(2, 1) + math.hypot(2, 1.5) + math.hypot(2, 2)) / 3 / 0.5
    assert out.desired_speed == pytest.approx(desired)
    assert out.desired_speed == pytest.approx(5.0429967, abs=1e-6)
    assert out.throttle == pytest.approx((desired - 5.0) * SPEED_FIRST_STEP)
    # a left turn mirrors it
    left = PIDController().control(RIGHT_TURN * [1, -1], speed=5.0, target_point=target * [1, -1])
    assert left.steer == pytest.approx(-out.steer)


def test_steer_clipped() -> None:
    hard_right = np.array([[0.1, 3.0], [0.2, 4.0], [0.3, 5.0], [0.4, 6.0]])
    out = PIDController().control(hard_right, speed=1.0, target_point=np.array([0.5, 30.0]))
    assert out.steer == 1.0  # 0.97 * 1.06875 > 1


@pytest.mark.parametrize(
    ("waypoints", "speed", "brake"),
    [
        (STRAIGHT * 0.05, 0.0, True),  # desired 0.2 m/s < 0.4: brake even standing still
        (STRAIGHT * 0.1, 0.0, False),  # desired exactly 0.4: not below
        (STRAIGHT, 4.5, True),  # 4.5 / 4 = 1.125 > 1.1
        (STRAIGHT, 4.3, False),  # 1.075
        (STRAIGHT * 0.0, 0.0, True),  # all waypoints at the origin: desired 0
    ],
)
def test_brake_conditions(waypoints: np.ndarray, speed: float, brake: bool) -> None:
    out = PIDController().control(waypoints, speed=speed, target_point=FAR_AHEAD)
    assert out.brake == (1.0 if brake else 0.0)
    if brake:
        assert out.throttle == 0.0


def test_throttle_clipping() -> None:
    # speed error 4 m/s is clipped to 0.25 before the PID: 0.25 * 6.0125 = 1.503 -> clipped to 0.75
    out = PIDController().control(STRAIGHT, speed=0.0, target_point=FAR_AHEAD)
    assert out.throttle == 0.75
    # just under the clip: 0.1 m/s error -> 0.60125 (not clipped)
    assert PIDController().control(STRAIGHT, speed=3.9, target_point=FAR_AHEAD).throttle == pytest.approx(
        0.60125
    )
    # faster than desired (but not braking): the error is clipped to 0 and so is the throttle
    slow = PIDController().control(STRAIGHT, speed=4.2, target_point=FAR_AHEAD)
    assert (slow.brake, slow.throttle) == (0.0, 0.0)
    # the 0.25 clip acts on the PID's input: errors of 0.3 and 4 m/s both enter the window as 0.25, which the
    # next step shows: 5 * 0.05 + 0.5 * (0.25 + 0.05) / 40 + 1.0 * (0.05 - 0.25) = 0.05375
    for first_speed in (3.7, 0.0):
        pid = PIDController()
        assert pid.control(STRAIGHT, speed=first_speed, target_point=FAR_AHEAD).throttle == 0.75
        second = pid.control(STRAIGHT, speed=3.95, target_point=FAR_AHEAD)
        assert second.throttle == pytest.approx(5.0 * 0.05 + 0.5 * (0.25 + 0.05) / 40 + 1.0 * (0.05 - 0.25))
        assert second.throttle == pytest.approx(0.05375)


def test_target_override_smaller_angle() -> None:
    target = np.array([10.0, 0.5])  # angle 0.0317 < aim angle 0.156
    out = PIDController().control(RIGHT_TURN, speed=5.0, target_point=target)
    assert out.used_target is True
    angle_target = math.degrees(math.pi / 2 - math.atan2(10.0, 0.5)) / 90
    assert out.steer == pytest.approx(angle_target * TURN_FIRST_STEP)


def test_target_override_large_disagreement_close() -> None:
    # straight waypoints (angle 0, last-segment angle 0); the target is 45 degrees right (0.5)
    close = PIDController().control(STRAIGHT, speed=3.0, target_point=np.array([5.0, 5.0]))
    assert close.used_target is True  # |0.5 - 0| > 0.3 and 5 m < 10 m
    assert close.steer == pytest.approx(0.5 * TURN_FIRST_STEP)
    far = PIDController().control(STRAIGHT, speed=3.0, target_point=np.array([15.0, 15.0]))
    assert far.used_target is False  # same angle, but 15 m ahead
    assert far.steer == 0.0
    small = PIDController().control(STRAIGHT, speed=3.0, target_point=np.array([5.0, 1.0]))
    assert small.used_target is False  # angle 0.126: |0.126 - 0| <= 0.3, and not smaller than |0|


def test_pid_window_and_integral() -> None:
    pid = PID(1.0, 1.0, 1.0, window=4)
    outs = [pid.step(1.0) for _ in range(5)]
    # mean over a 4-slot window that starts with zeros; derivative against the previous error
    assert outs == pytest.approx([1 + 0.25 + 1, 1 + 0.5 + 0, 1 + 0.75 + 0, 1 + 1 + 0, 1 + 1 + 0])
    assert pid.step(0.0) == pytest.approx(0 + 0.75 - 1)  # oldest 1 dropped, a 0 enters
    assert pid.step(-2.0) == pytest.approx(-2 + (1 + 1 + 0 - 2) / 4 + (-2 - 0))
    pid.reset()
    assert pid.step(1.0) == pytest.approx(2.25)


def test_turn_window_over_40_steps() -> None:
    pid = PIDController()
    e = heading_angle(RIGHT_TURN[0])
    steers = [
        pid.control(RIGHT_TURN, speed=5.0, target_point=np.array([20.0, 10.0])).steer for _ in range(45)
    ]
    assert steers[0] == pytest.approx(e * TURN_FIRST_STEP)
    assert steers[1] == pytest.approx(0.75 * e + 0.75 * 2 * e / 40)  # derivative 0 from the second step
    assert steers[38] == pytest.approx(0.75 * e + 0.75 * 39 * e / 40)
    assert steers[39] == pytest.approx(1.5 * e)  # window full: mean = e
    assert steers[44] == pytest.approx(1.5 * e)


def test_speed_integral_runs_while_braking() -> None:
    # TCP steps the speed PID even when it brakes (the throttle is zeroed afterwards)
    pid = PIDController()
    braking = pid.control(STRAIGHT, speed=4.5, target_point=FAR_AHEAD)
    assert (braking.brake, braking.throttle) == (1.0, 0.0)  # delta = clip(-0.5) = 0 entered the window
    pid2 = PIDController()
    pid2.control(STRAIGHT, speed=3.8, target_point=FAR_AHEAD)  # delta 0.2 enters the window, no brake
    out = pid2.control(STRAIGHT, speed=3.9, target_point=FAR_AHEAD)  # delta 0.1
    assert out.throttle == pytest.approx(5.0 * 0.1 + 0.5 * (0.2 + 0.1) / 40 + 1.0 * (0.1 - 0.2))


def test_reset_and_input_validation() -> None:
    pid = PIDController()
    first = pid.control(RIGHT_TURN, speed=5.0, target_point=np.array([20.0, 10.0])).steer
    pid.control(RIGHT_TURN, speed=5.0, target_point=np.array([20.0, 10.0]))
    pid.reset()
    assert pid.control(RIGHT_TURN, speed=5.0, target_point=np.array([20.0, 10.0])).steer == pytest.approx(
        first
    )
    with pytest.raises(ValueError, match="at least 2 waypoints"):
        pid.control(np.array([[1.0, 0.0]]), speed=1.0, target_point=FAR_AHEAD)

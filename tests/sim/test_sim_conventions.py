"""Coordinate, heading, steering-sign and control-mapping conventions of the embedded simulator."""

from __future__ import annotations

import math

import numpy as np
import pytest

from moedrive.control.pid import Control, PIDController
from moedrive.sim.closed_loop import EpisodeConfig, run_route
from moedrive.sim.control import ControlMapping
from moedrive.sim.conventions import compass_from_heading, ego_to_world, heading_from_compass, world_to_ego
from moedrive.sim.recorder import frame_annotation
from moedrive.sim.scenarios import RouteSpec, make_env


def reader_transform(points, ego_xy, theta):
    """The Bench2Drive spec's transform, written out independently of moedrive's code."""
    phi = theta - math.pi / 2
    rotation = np.array([[math.cos(phi), math.sin(phi)], [-math.sin(phi), math.cos(phi)]])
    return (np.asarray(points) - np.asarray(ego_xy)) @ rotation.T


def test_compass_heading_of_the_four_directions():
    # highway-env headings: 0 east, +pi/2 south (y grows down), -pi/2 north. Compass: 0 north, pi/2 east.
    assert compass_from_heading(-math.pi / 2) == pytest.approx(0.0)
    assert compass_from_heading(0.0) == pytest.approx(math.pi / 2)
    assert abs(compass_from_heading(math.pi / 2)) == pytest.approx(math.pi)
    assert heading_from_compass(compass_from_heading(0.3)) == pytest.approx(0.3)


@pytest.mark.parametrize("heading", [0.0, 0.7, -2.0, math.pi / 2])
def test_world_to_ego_matches_the_spec_and_inverts(heading):
    ego = np.array([10.0, -3.0])
    theta = compass_from_heading(heading)
    forward = np.array([math.cos(heading), math.sin(heading)])
    right = np.array([-math.sin(heading), math.cos(heading)])
    point = ego + 7.0 * forward + 2.0 * right
    np.testing.assert_allclose(world_to_ego(point, ego, theta), [7.0, 2.0], atol=1e-9)
    np.testing.assert_allclose(reader_transform(point, ego, theta), [7.0, 2.0], atol=1e-9)
    np.testing.assert_allclose(ego_to_world(np.array([7.0, 2.0]), ego, theta), point, atol=1e-9)


def test_reader_module_agrees():
    from moedrive.data.bench2drive.samples import world_to_ego as reader

    points = np.array([[3.0, 4.0], [-1.0, 2.5]])
    ego, theta = np.array([0.5, -1.0]), 1.1
    np.testing.assert_allclose(reader(points, ego, theta), world_to_ego(points, ego, theta), atol=1e-12)


def test_control_mapping_numbers():
    mapping = ControlMapping()
    full_throttle = Control(
        throttle=0.75, brake=0.0, steer=0.1, desired_speed=5.0, aim=(1.0, 0.0), used_target=False
    )
    assert mapping.physical(full_throttle) == pytest.approx((3.0, 0.3))
    braking = Control(
        throttle=0.0, brake=1.0, steer=-1.0, desired_speed=0.0, aim=(1.0, 0.0), used_target=False
    )
    assert mapping.physical(braking) == pytest.approx((-8.0, -0.6))  # steering clipped to the action range
    coasting = Control(
        throttle=0.0, brake=0.0, steer=0.0, desired_speed=5.0, aim=(1.0, 0.0), used_target=False
    )
    np.testing.assert_allclose(mapping.to_action(coasting), [1.0 / 3.0, 0.0])  # 0 m/s^2 in [-8, 4]
    np.testing.assert_allclose(mapping.to_action(braking), [-1.0, -1.0])


def test_positive_steering_turns_the_ego_right():
    env = make_env(RouteSpec("SimSpeedLimit", seed=3, route_id=0))
    start, theta0 = env.vehicle.position.copy(), compass_from_heading(env.vehicle.heading)
    heading0 = env.vehicle.heading
    for _ in range(10):
        env.step(np.array([1.0 / 3.0, 0.5]))  # coast, steer +0.3 rad
    assert env.vehicle.heading > heading0 + 0.1
    forward, right = reader_transform(env.vehicle.position, start, theta0)
    assert forward > 5.0 and right > 0.5


def test_pid_steers_right_for_waypoints_on_the_right():
    pid, mapping = PIDController(), ControlMapping()
    waypoints = np.array([[2.5, 0.5], [5.0, 1.5], [7.5, 3.0], [10.0, 5.0]])
    control = pid.control(waypoints, 5.0, np.array([10.0, 6.0]))
    assert control.steer > 0 and mapping.to_action(control)[1] > 0


def right_turn_route() -> RouteSpec:
    for seed in range(50):
        spec = RouteSpec("SimUnsignalizedIntersection", seed=seed, route_id=seed)
        if make_env(spec).params["turn"] == "right":
            return spec
    raise AssertionError("no right-turn route in 50 seeds")


def test_clip_of_a_right_turn_has_positive_right_offsets():
    """Annotations the recorder writes while the expert drives straight up to a junction and turns right:
    the spec's transform of later positions into an earlier frame gives positive forward, and a positive
    right offset through the turn."""
    from moedrive.sim.policies import ExpertPolicy

    annotations = []

    def collect(env, state):
        annotations.append(frame_annotation(env, state, ControlMapping()))

    run_route(right_turn_route(), ExpertPolicy(), EpisodeConfig(), on_step=collect)
    xy = np.array([[a["x"], a["y"]] for a in annotations])
    theta = np.array([a["theta"] for a in annotations])
    route_s = np.array([a["route_s"] for a in annotations])
    moving = np.array([a["speed"] for a in annotations]) > 1.0
    before = int(np.flatnonzero((route_s < 85.0) & moving)[0])
    straight = reader_transform(xy[before + 5 : before + 20], xy[before], theta[before])
    assert (straight[:, 0] > 0).all() and np.abs(straight[:, 1]).max() < 0.3
    entry = int(np.flatnonzero(route_s > 97.0)[0])  # the right-turn connector starts at s = 100 m
    turning = reader_transform(xy[entry + 5 : entry + 40], xy[entry], theta[entry])
    assert (turning[:, 0] > 0).all()
    assert turning[-1, 1] > 4.0  # it ends up well to the right of where it entered
    assert theta[entry + 40] - theta[entry] > 1.0  # compass heading grows (clockwise) by about 90 degrees

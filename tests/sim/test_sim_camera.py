"""The ego-aligned top-down camera: geometry, what is visible in it, and its cost."""

from __future__ import annotations

import numpy as np

from moedrive.sim.camera import CameraConfig, TopDownCamera
from moedrive.sim.scenarios import RouteSpec, make_env
from moedrive.sim.scenarios.base import EGO_COLOR
from moedrive.sim.world import LIGHT_COLORS, TrafficLight


def near(image: np.ndarray, color, tolerance: int = 40) -> np.ndarray:
    return np.abs(image.astype(int) - np.array(color)).max(axis=-1) < tolerance


def test_image_shape_and_ego_position():
    camera = TopDownCamera()
    env = make_env(RouteSpec("SimCutIn", seed=0, route_id=0))
    image = camera.render(env)
    config = camera.config
    assert image.shape == (config.height, config.width, 3) and image.dtype == np.uint8
    u, v = (int(round(x)) for x in config.ego_pixel)
    assert near(image[v - 2 : v + 2, u - 2 : u + 3], EGO_COLOR).sum() >= 5
    # The ego faces right: the road continues ahead (columns to the right of the ego are road-grey on its row).
    assert near(image[v, u + 10 :], CameraConfig().road_color, 30).mean() > 0.8


def test_other_sizes_and_right_is_down():
    camera = TopDownCamera(CameraConfig(height=32, width=80, meters_per_pixel=1.0, ego_column=0.25))
    env = make_env(RouteSpec("SimSpeedLimit", seed=0, route_id=0))
    image = camera.render(env)
    assert image.shape == (32, 80, 3)
    # The ego drives in the right lane of a two-lane road: more road above it (its left) than below.
    v = 16
    column = near(image[:, 25], CameraConfig().road_color, 35)
    assert column[:v].sum() > column[v:].sum()


def test_traffic_light_is_visible_in_its_colour():
    env = make_env(RouteSpec("SimTrafficLight", seed=0, route_id=0))
    lane = env.road.network.get_lane(("o0", "ir0", 0))
    env.vehicle.position = lane.position(80.0, 0.0)  # 20 m before the stop line
    camera = TopDownCamera()
    states = set()
    for _ in range(3):
        image = camera.render(env)
        light = next(
            o for o in env.road.objects if isinstance(o, TrafficLight) and o.approach_lane == ("o0", "ir0", 0)
        )
        ahead = lane.length - lane.local_coordinates(env.vehicle.position)[0]  # metres to the stop line
        u = int(camera.config.ego_pixel[0] + ahead / camera.config.meters_per_pixel)
        patch = image[:, u - 3 : u + 3]
        assert near(patch, LIGHT_COLORS[light.state]).sum() >= 3, light.state
        states.add(light.state)
        for _ in range(40):
            env.step(np.array([-1.0, 0.0]))
    assert len(states) >= 2


def test_speed_limit_zone_marker_is_visible():
    env = make_env(RouteSpec("SimSpeedLimit", seed=0, route_id=0))
    lane = env.road.network.get_lane(("n0", "n1", 1))
    env.vehicle.position = lane.position(env.params["zone_start"] - 10.0, 0.0)
    image = TopDownCamera().render(env)
    assert near(image, (220, 30, 30), 50).sum() > 20

"""The scenario suite: ids, determinism, geometry of routes, commands and target points."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from moedrive.sim.conventions import CHANGELANELEFT, LANEFOLLOW, LEFT, RIGHT, STRAIGHT
from moedrive.sim.route import TARGET_POINT_DISTANCE
from moedrive.sim.scenarios import SCENARIO_TYPES, RouteSpec, make_env, suite
from moedrive.subsets import EMBEDDED_SCENARIO_TYPE_SUBSETS, SUBSETS


def test_two_types_per_ability_three_for_traffic_sign_and_eleven_in_all():
    assert len(SCENARIO_TYPES) == 11 and set(SCENARIO_TYPES) == set(EMBEDDED_SCENARIO_TYPE_SUBSETS)
    per_ability = Counter(SUBSETS[subsets[0]] for subsets in EMBEDDED_SCENARIO_TYPE_SUBSETS.values())
    assert per_ability == {**dict.fromkeys(SUBSETS, 2), "traffic_sign": 3}
    assert SCENARIO_TYPES[-1] == "SimSignedJunction"  # appended: the earlier types keep their ids and seeds


def test_suite_ids_are_stable_unique_and_disjoint_by_first_index():
    a, b = suite(3), suite(3)
    assert a == b and len(a) == 33
    assert len({r.route_id for r in a}) == 33 and len({r.clip_name for r in a}) == 33
    assert a[0].clip_name == "SimOnRampMerge_Town01_Route0_Weather0"
    assert a[4].clip_name == "SimCutIn_Town01_Route10001_Weather0"
    assert a[29].clip_name == "SimSpeedLimit_Town01_Route90002_Weather0" and a[29].seed == 9002
    assert a[30].clip_name == "SimSignedJunction_Town01_Route100000_Weather0" and a[30].seed == 10000
    evaluation = suite(3, first_index=500)
    assert not {r.route_id for r in a} & {r.route_id for r in evaluation}
    assert {r.seed for r in suite(1, base_seed=7)} == {r.seed + 7 for r in suite(1)}
    assert len({r.route_id for r in suite(3, first_index=1000) + a}) == 66
    with pytest.raises(ValueError):
        suite(2, first_index=9999)


@pytest.mark.parametrize("sim_type", SCENARIO_TYPES)
def test_every_type_builds_steps_and_is_deterministic(sim_type):
    spec = RouteSpec(sim_type, seed=11, route_id=11)
    runs = []
    for _ in range(2):
        env = make_env(spec)
        assert 10.0 <= env.time_limit_s <= 35.0 and 60.0 < env.route.length < 250.0
        for _ in range(8):  # continuous actions: the overridden rewards must not crash
            env.step(np.array([0.5, 0.0]))
        runs.append(np.array([v.position for v in env.road.vehicles]))
    np.testing.assert_array_equal(runs[0], runs[1])
    other = make_env(RouteSpec(sim_type, seed=12, route_id=12))
    first = make_env(spec)

    def layout(e):
        return sorted(
            (round(float(v.position[0]), 3), round(float(v.position[1]), 3))
            for v in e.road.vehicles + e.road.objects
        )

    assert layout(first) != layout(other), "different seeds should draw different scenes"


def test_target_point_is_25_m_on_straight_roads_and_closer_in_curves():
    env = make_env(RouteSpec("SimCutIn", seed=0, route_id=0))
    s, _ = env.route.project(env.vehicle.position)
    assert env.route.target_distance(s, env.vehicle.position) == TARGET_POINT_DISTANCE
    ring = make_env(RouteSpec("SimRoundabout", seed=0, route_id=0))
    entry = ring.route.stop_lines[0].s
    distance = ring.route.target_distance(entry + 10.0)
    assert 8.0 <= distance < 20.0
    # The chord to the target stays within 1 m of the route.
    start, end = ring.route.path_point(entry + 10.0), ring.route.target_point(entry + 10.0)
    chord = (end - start) / np.linalg.norm(end - start)
    for x in np.arange(entry + 10.0, entry + 10.0 + distance, 1.0):
        rel = ring.route.path_point(x) - start
        assert abs(rel[0] * chord[1] - rel[1] * chord[0]) <= 1.0 + 1e-6


def test_commands_follow_the_route():
    merge = make_env(RouteSpec("SimOnRampMerge", seed=0, route_id=0))
    zone = merge.route.offset_zones[0]
    assert merge.route.command(5.0, 0.0) == LANEFOLLOW
    assert merge.route.command(zone.s_start - 10.0, 0.0) == CHANGELANELEFT  # the route is a lane left by then
    assert merge.route.command(zone.s_end + 5.0, -4.0) == LANEFOLLOW  # done: the ego is on the main road
    expected = {"left": LEFT, "right": RIGHT, "straight": STRAIGHT}
    for seed in range(12):
        env = make_env(RouteSpec("SimUnsignalizedIntersection", seed=seed, route_id=seed))
        stop = env.route.stop_lines[0].s
        assert env.route.command(stop - 40.0, 0.0) == LANEFOLLOW
        assert env.route.command(stop - 5.0, 0.0) == expected[env.params["turn"]]


def test_route_completion_and_goal():
    env = make_env(RouteSpec("SimSpeedLimit", seed=0, route_id=0))
    route = env.route
    assert route.completion(route.start_s) == 0.0
    assert route.completion(route.start_s + route.length / 2) == pytest.approx(50.0)
    assert route.completion(route.goal_s + 10.0) == 100.0
    assert route.speed_limit_at(env.params["zone_start"] + 5.0) == pytest.approx(env.params["zone_limit"])

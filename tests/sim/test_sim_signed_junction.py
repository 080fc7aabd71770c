"""SimSignedJunction: one junction approach under a STOP, a YIELD or a priority sign; averaging the three fails.

Routes from index 3000 on (the calibration routes: not recorded, not driven by ``moedrive drive``, the demo or the
study's held-out routes).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from moedrive.sim import scoring
from moedrive.sim.camera import CameraConfig, TopDownCamera
from moedrive.sim.closed_loop import run_route
from moedrive.sim.conventions import compass_from_heading, world_to_ego
from moedrive.sim.policies import ExpertPolicy, ZeroPolicy
from moedrive.sim.route import StopLine
from moedrive.sim.scenarios import RouteSpec, make_env, suite
from moedrive.sim.scenarios.signs import SIGN_COLORS, VARIANTS, JunctionSign

ROUTES = suite(12, first_index=3000, types=("SimSignedJunction",))


@pytest.fixture(scope="module")
def by_variant() -> dict[str, RouteSpec]:
    """The first calibration route of each variant."""
    out: dict[str, RouteSpec] = {}
    for spec in ROUTES:
        out.setdefault(make_env(spec).params["variant"], spec)
    return out


class GoPolicy:
    """Always go: head for the target point at the cruise speed (8.5 m/s), whatever the sign or the traffic."""

    name = "go"
    needs_image = False

    def reset(self) -> None:
        pass

    def act(self, obs) -> np.ndarray:
        direction = obs.target_point / max(float(np.linalg.norm(obs.target_point)), 1e-6)
        return (direction[None] * 8.5 * np.array([[0.5], [1.0], [1.5], [2.0]])).astype(np.float32)


class AlwaysYield(ExpertPolicy):
    """The expert told that every approach is a yield line: it waits for the crossing traffic to pass first."""

    def act(self, obs):
        env = obs.world
        if not any(stop.kind == "yield" for stop in env.route.stop_lines):
            line = StopLine(100.0, "yield", conflict_end_s=122.0, others_min_speed=5.0)
            env.route = dataclasses.replace(env.route, stop_lines=(line,))
        return super().act(obs)


def test_the_seed_draws_every_variant_and_rebuilds_the_same_scene(by_variant):
    assert set(by_variant) == set(VARIANTS)
    spec = by_variant["yield"]

    def scene(env):
        return sorted(
            (round(float(v.position[0]), 4), round(float(v.position[1]), 4), round(float(v.speed), 4))
            for v in env.road.vehicles
        )

    a, b = make_env(spec), make_env(spec)
    assert a.params == b.params and scene(a) == scene(b) and len(scene(a)) >= 3  # the ego and two timed cars
    holds = [v.lights for v in make_env(by_variant["priority"]).road.vehicles[1:]]
    assert holds and all(lights for lights in holds)  # priority: the crossing traffic gives way to the ego
    assert all(not v.lights for v in a.road.vehicles[1:])  # yield: it has the right of way
    kinds = {v: [s.kind for s in make_env(spec).route.stop_lines] for v, spec in by_variant.items()}
    assert kinds == {"stop": ["stop"], "yield": ["yield"], "priority": []}


@pytest.mark.parametrize("variant", VARIANTS)
def test_the_expert_drives_each_variant(by_variant, variant):
    record = run_route(by_variant[variant], ExpertPolicy())
    assert scoring.is_success(record) and record["status"] == "Perfect", record["status"]
    assert record["scores"]["score_composed"] == 100.0
    assert record["meta"]["duration_game"] < 25.0  # the 30 s limit leaves room


def test_the_zero_policy_fails(by_variant):
    record = run_route(by_variant["stop"], ZeroPolicy())
    assert record["status"] == "Failed - Agent got blocked" and record["scores"]["score_composed"] < 10.0


def test_going_through_collides_on_yield_and_runs_the_stop(by_variant):
    crash = run_route(by_variant["yield"], GoPolicy())
    assert crash["status"] == "Failed" and crash["infractions"]["collisions_vehicle"], crash["infractions"]
    rolled = run_route(by_variant["stop"], GoPolicy())
    assert rolled["status"] == "Completed" and not scoring.is_success(rolled)
    assert len(rolled["infractions"]["stop_infraction"]) == 1
    assert rolled["infractions"]["stop_infraction"][0].startswith("Agent ran a stop with id=0 at (x=")
    assert rolled["scores"]["score_composed"] == pytest.approx(80.0)  # 100 % completion x 0.8
    fine = run_route(by_variant["priority"], GoPolicy())  # going is right where the ego has priority
    assert scoring.is_success(fine)


def test_waiting_for_the_crossing_traffic_deadlocks_on_priority(by_variant):
    record = run_route(by_variant["priority"], AlwaysYield())
    assert record["status"] == "Failed - Agent got blocked" and record["scores"]["score_route"] < 60.0
    assert not scoring.is_success(record)


def test_the_sign_is_visible_and_differs_between_variants(by_variant):
    camera, config = TopDownCamera(), CameraConfig()
    for variant, spec in by_variant.items():
        env = make_env(spec)
        sign = next(o for o in env.road.objects if isinstance(o, JunctionSign))
        for _ in range(20):  # 2 s of the approach: the sign comes closer
            env.step(np.array([0.0, 0.0]))
        image = camera.render(env)
        ego = env.vehicle
        col, row = config.ego_to_pixel(
            world_to_ego(sign.position, ego.position, compass_from_heading(ego.heading))
        )
        assert 0 <= col < config.width and config.height / 2 < row < config.height  # ahead, right of the ego
        patch = image[int(row) - 4 : int(row) + 5, int(col) - 4 : int(col) + 5].reshape(-1, 3).astype(int)
        counts = {
            k: int((np.abs(patch - np.array(c)).max(axis=1) < 40).sum()) for k, c in SIGN_COLORS.items()
        }
        # several pixels of the sign's own colour, more than of any other variant's sign colour
        assert counts[variant] >= 6 and all(counts[variant] > n for k, n in counts.items() if k != variant), (
            variant,
            counts,
        )

"""Closed-loop evaluation: the expert succeeds, the zero policy does not, records follow the leaderboard."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from moedrive.inference import Plan
from moedrive.sim import scoring
from moedrive.sim.closed_loop import POLICY_DT, evaluate_suite, global_record, run_route
from moedrive.sim.policies import ExpertPolicy, PlannerPolicy, ZeroPolicy
from moedrive.sim.scenarios import SCENARIO_TYPES, RouteSpec, suite

LEADERBOARD_INFRACTIONS = {
    "collisions_pedestrian",
    "collisions_vehicle",
    "collisions_layout",
    "red_light",
    "stop_infraction",
    "outside_route_lanes",
    "min_speed_infractions",
    "route_dev",
    "route_timeout",
    "vehicle_blocked",
    "scenario_timeouts",
    "yield_emergency_vehicle_infractions",
}


@pytest.fixture(scope="module")
def expert_results(tmp_path_factory):
    """The expert over two routes of every type (the suite's evaluation routes), written as a results file."""
    out = tmp_path_factory.mktemp("expert") / "results.json"
    data = evaluate_suite(ExpertPolicy, suite(2, first_index=500), out, progress=False)
    return data, out


def test_expert_drives_the_suite(expert_results):
    data, _ = expert_results
    records = data["_checkpoint"]["records"]
    summary = data["_checkpoint"]["global_record"]
    per_type = summary["per_type"]
    assert set(per_type) == set(SCENARIO_TYPES)
    failed = [
        (r["meta"]["route_name"], r["status"], r["meta"]["termination"])
        for r in records
        if not scoring.is_success(r)
    ]
    assert summary["driving_score"] >= 90.0, failed
    assert summary["success_rate"] >= 85.0, failed
    assert sum(not scoring.is_success(r) for r in records) <= 2, failed
    assert all(v["success_rate"] >= 50.0 for v in per_type.values()), per_type
    assert sum(v["routes"] for v in per_type.values()) == len(records) == 2 * len(SCENARIO_TYPES) == 22
    assert sum(v["successes"] for v in per_type.values()) == sum(scoring.is_success(r) for r in records)


def test_records_follow_the_leaderboard_format(expert_results):
    data, out = expert_results
    on_disk = json.loads(out.read_text())
    assert on_disk["_checkpoint"]["progress"] == [22, 22]
    for record in on_disk["_checkpoint"]["records"]:
        assert set(record["infractions"]) == LEADERBOARD_INFRACTIONS
        assert set(record["scores"]) == {"score_route", "score_penalty", "score_composed"}
        assert record["route_id"].startswith("RouteScenario_") and record["scenario_name"] in SCENARIO_TYPES
        assert record["status"] in (
            "Perfect",
            "Completed",
            "Failed",
            "Failed - Agent got blocked",
            "Failed - Agent timed out",
            "Failed - Agent deviated from the route",
        )
        assert record["scores"]["score_composed"] == pytest.approx(
            scoring.compose_route_score(record["scores"]["score_route"], record["infractions"]), abs=1e-4
        )
        assert (
            set(record["meta"]["expert_usage"]) == {"rule_expert"}
            and len(record["meta"]["expert_log"]) == record["meta"]["steps"]
        )
    glob = on_disk["_checkpoint"]["global_record"]
    assert {"scores_mean", "infractions", "driving_score", "success_rate", "ability_success"} <= set(glob)
    # the summary and the Bench2Drive scorer's figures are one aggregation (rounded for the summary)
    scores = on_disk["b2d_scores"]
    records = on_disk["_checkpoint"]["records"]
    assert scores["driving_score"] == sum(r["scores"]["score_composed"] for r in records) / 22
    assert glob["driving_score"] == glob["scores_mean"]["score_composed"] == round(scores["driving_score"], 4)
    assert glob["success_rate"] == round(scores["success_rate"], 4)
    assert glob["ability_success"] == {a: round(v, 2) for a, v in scores["abilities"].items()}
    assert glob["multi_ability_mean"] == round(scores["multi_ability_mean"], 4)


def test_global_record_rounds_the_one_aggregation():
    """Merging 1 of 3, Overtaking 1 of 7: the MultiAbility mean is the mean of the unrounded rates
    (Bench2Drive's ability_benchmark.py), 23.8095, not the mean of the 2-decimal rates (23.81)."""
    from moedrive.evaluation.score import make_route_record

    kinds = ["SimCutIn"] * 3 + ["SimSlowLeader"] * 7
    records = []
    for i, kind in enumerate(kinds):
        ok = i in (0, 3)
        failure = "" if ok else "Agent got blocked"
        meta = {"driven_m": 100.0, "route_length": 120.0}
        records.append(
            make_route_record(
                f"RouteScenario_{i}_rep0", kind, 100.0 if ok else 50.0, {}, failure, index=i, meta=meta
            )
        )
    glob = global_record(records, 12)
    assert glob["ability_success"] == {
        "merging": 33.33,
        "overtaking": 14.29,
        "emergency_brake": None,
        "give_way": None,
        "traffic_sign": None,
    }
    assert glob["multi_ability_mean"] == round((100 / 3 + 100 / 7) / 2, 4) == 23.8095
    assert glob["driving_score"] == glob["scores_mean"]["score_composed"] == round(600 / 12, 4) == 50.0
    assert glob["success_rate"] == round(200 / 12, 4) == 16.6667
    assert glob["status"] == "Failed"  # 10 of 12 routes
    assert glob["per_type"] == {
        "SimCutIn": {"routes": 3, "successes": 1, "driving_score": 66.667, "success_rate": 33.33},
        "SimSlowLeader": {"routes": 7, "successes": 1, "driving_score": 57.143, "success_rate": 14.29},
    }
    assert len(glob["meta"]["exceptions"]) == 8


def test_zero_policy_scores_far_below_the_expert(expert_results):
    routes = [
        r for r in suite(1, first_index=500) if r.sim_type in ("SimCutIn", "SimTrafficLight", "SimRoundabout")
    ]
    data = evaluate_suite(ZeroPolicy, routes, progress=False)
    zero = data["_checkpoint"]["global_record"]
    assert zero["success_rate"] == 0.0
    assert zero["driving_score"] < expert_results[0]["_checkpoint"]["global_record"]["driving_score"] - 60.0
    for record in data["_checkpoint"]["records"]:
        assert record["status"] in ("Failed - Agent got blocked", "Failed - Agent timed out")
        assert record["scores"]["score_route"] < 5.0


def test_a_record_splits_its_wall_time_into_policy_render_and_simulation():
    # what `moedrive bench --suites closed_loop` measures (the cost itself is a benchmark, not a test)
    spec = RouteSpec("SimTrafficLight", seed=3, route_id=3)  # the heaviest scenario (most traffic)
    for policy in (ExpertPolicy(), ZeroPolicy()):
        start = time.perf_counter()
        record = run_route(spec, policy)
        elapsed = time.perf_counter() - start
        meta = record["meta"]
        timings = meta["timings_s"]
        assert set(timings) == {"policy", "render", "sim"} and timings["sim"] > 0
        assert sum(timings.values()) <= meta["duration_system"] <= elapsed
        assert meta["steps"] == round(meta["duration_game"] / POLICY_DT)


def test_collision_is_scored_with_its_penalty():
    class Straight:
        """Drive straight at 9 m/s regardless of anything: runs into the cut-in car or the blocker."""

        needs_image = False
        name = "blind"

        def reset(self):
            pass

        def act(self, obs):
            return np.stack([np.arange(1, 5) * 4.5, np.zeros(4)], axis=1)

    record = run_route(RouteSpec("SimStaticObstacle", seed=1, route_id=1), Straight())
    assert record["status"] == "Failed" and record["meta"]["termination"] == "collision"
    assert len(record["infractions"]["collisions_layout"]) == 1
    assert record["scores"]["score_penalty"] == pytest.approx(0.65)
    assert record["scores"]["score_composed"] == pytest.approx(
        0.65 * record["scores"]["score_route"], abs=1e-3
    )


class FakePlanner:
    """Stands in for moedrive.inference.Planner: follows the target point at 6 m/s, names an expert."""

    image_size = (32, 64)
    camera_crop = None
    expert_names = ["global", "merging"]

    def __init__(self):
        self.images = []

    def plan(self, image, speed, target_point, command, all_experts=False):
        self.images.append(image.shape)
        direction = np.asarray(target_point) / max(np.linalg.norm(target_point), 1e-6)
        waypoints = np.arange(1, 5)[:, None] * 3.0 * direction[None]
        expert = "merging" if command == 5 else "global"
        return Plan(
            waypoints=waypoints, expert=expert, expert_index=self.expert_names.index(expert), uncertainty=0.2
        )


def test_planner_policy_adapter_feeds_the_prepared_camera():
    planner = FakePlanner()
    record = run_route(RouteSpec("SimSpeedLimit", seed=0, route_id=0), PlannerPolicy(planner))
    assert planner.images and set(planner.images) == {(32, 64, 3)}
    assert record["meta"]["expert_usage"] == {"global": 1.0}
    assert record["scores"]["score_route"] > 50.0


def test_a_policy_that_raises_is_failed_agent_crashed():
    class Broken:
        needs_image = False

        def reset(self):
            pass

        def act(self, obs):
            raise RuntimeError("boom")

    record = run_route(RouteSpec("SimCutIn", seed=0, route_id=0), Broken())
    assert record["status"] == "Failed - Agent crashed" and "boom" in record["meta"]["agent_error"]

"""The one closed-loop aggregation (moedrive.evaluation.score.closed_loop_score) against hand-computed figures,
its route shares, and the fixtures' figures to the last digit."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from moedrive.evaluation.b2d_score import score_results
from moedrive.evaluation.results_file import load_results
from moedrive.evaluation.score import SUCCESS_STATUSES, closed_loop_score, make_route_record
from moedrive.study.report import route_scores

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "b2d"


def _embedded_records() -> list[dict]:
    """Six routes of three embedded abilities; DS 466 over the routes, successes 3 (hand-computed below)."""
    return [
        make_route_record("RouteScenario_1_rep0", "SimCutIn", 100.0),  # merging, Perfect: success
        make_route_record(
            "RouteScenario_2_rep0", "SimCutIn", 50.0, {"vehicle_blocked": ["b"]}, "Agent got blocked"
        ),
        make_route_record(
            "RouteScenario_3_rep0", "SimOnRampMerge", 100.0, {"collisions_vehicle": ["c"]}
        ),  # 60
        make_route_record("RouteScenario_4_rep0", "SimStaticObstacle", 100.0),  # overtaking: success
        make_route_record("RouteScenario_5_rep0", "SimTrafficLight", 100.0, {"min_speed_infractions": ["s"]}),
        make_route_record("RouteScenario_6_rep0", "SimSpeedLimit", 80.0, {"red_light": ["r"]}),  # Failed, 56
    ]


def test_hand_computed_figures() -> None:
    records = _embedded_records()
    assert [r["scores"]["score_composed"] for r in records] == [100.0, 50.0, 60.0, 100.0, 100.0, 56.0]
    score = closed_loop_score(records, None, "embedded")
    assert score["driving_score"] == pytest.approx(466 / 6)
    assert score["success_rate"] == 50.0
    assert score["successes"] == 3
    assert score["ability_counts"] == {
        "merging": [1, 3],
        "overtaking": [1, 1],
        "emergency_brake": [0, 0],
        "give_way": [0, 0],
        "traffic_sign": [1, 2],
    }
    assert score["abilities"] == {
        "merging": pytest.approx(100 / 3),
        "overtaking": 100.0,
        "emergency_brake": None,
        "give_way": None,
        "traffic_sign": 50.0,
    }
    assert score["multi_ability_mean"] == pytest.approx(
        (100 / 3 + 100 + 50) / 3
    )  # abilities without routes out
    assert (score["routes_scored"], score["routes_total"], score["unmatched_scenario_types"]) == (6, 6, {})


def test_missing_routes_count_as_zero_in_ds_and_sr_only() -> None:
    score = closed_loop_score(_embedded_records(), 10, "embedded")
    assert score["driving_score"] == pytest.approx(46.6)
    assert score["success_rate"] == 30.0
    assert score["multi_ability_mean"] == pytest.approx(
        (100 / 3 + 100 + 50) / 3
    )  # ability denominators: scored
    assert (score["routes_scored"], score["routes_total"]) == (6, 10)


def test_route_shares_average_to_the_figures() -> None:
    score = closed_loop_score(_embedded_records(), None, "embedded")
    shares = score["route_shares"]
    assert shares["ds"] == [100.0, 50.0, 60.0, 100.0, 100.0, 56.0]
    assert shares["success"] == [100.0, 0.0, 0.0, 100.0, 100.0, 0.0]
    # weight of a route: 1 / (3 abilities present x routes of its ability), times 6 routes
    assert shares["ma"] == pytest.approx([100 * 6 / 9, 0.0, 0.0, 100 * 6 / 3, 100 * 6 / 6, 0.0])
    assert np.mean(shares["ds"]) == pytest.approx(score["driving_score"])
    assert np.mean(shares["success"]) == pytest.approx(score["success_rate"])
    assert np.mean(shares["ma"]) == pytest.approx(score["multi_ability_mean"])
    # the study's per-route matrices are exactly these shares
    vectors = route_scores(_embedded_records())
    for key in ("ds", "success", "ma"):
        assert vectors[key].tolist() == shares[key]


def test_a_route_in_two_abilities_counts_in_both() -> None:
    records = [
        make_route_record("RouteScenario_1_rep0", "BlockedIntersection_1", 100.0),  # emergency_brake + sign
        make_route_record("RouteScenario_2_rep0", "ParkingCutIn_3", 40.0, {}, "Agent got blocked"),  # brake
        make_route_record("RouteScenario_3_rep0", "LaneChange_1", 100.0),  # a training name: in no list
    ]
    score = closed_loop_score(records, 220, "bench2drive")
    assert score["driving_score"] == pytest.approx(240 / 220)
    assert score["success_rate"] == pytest.approx(200 / 220)
    assert score["ability_counts"]["emergency_brake"] == [1, 2]
    assert score["ability_counts"]["traffic_sign"] == [1, 1]
    assert score["abilities"] == {
        "merging": None, "overtaking": None, "emergency_brake": 50.0, "give_way": None, "traffic_sign": 100.0,
    }  # fmt: skip
    assert score["multi_ability_mean"] == 75.0
    assert score["unmatched_scenario_types"] == {"LaneChange": 1}
    # route 1 carries both abilities' weights; the unmatched route none
    assert score["route_shares"]["ma"] == pytest.approx([100 * 3 * (1 / 4 + 1 / 2), 0.0, 0.0])
    assert np.mean(score["route_shares"]["ma"]) == pytest.approx(75.0)


def test_errors_name_the_problem() -> None:
    records = _embedded_records()
    with pytest.raises(ValueError, match="at least the 6 records, got 5"):
        closed_loop_score(records, 5, "embedded")
    with pytest.raises(ValueError, match="routes_total must be positive"):
        closed_loop_score([], 0)
    with pytest.raises(ValueError, match="unknown abilities table 'carla'"):
        closed_loop_score(records, None, "carla")
    odd = make_route_record("RouteScenario_9_rep0", "Accident_1", 100.0)
    with pytest.raises(
        ValueError, match=r"record RouteScenario_9_rep0: scenario 'Accident_1' .* not an embedded"
    ):
        closed_loop_score([*records, odd], None, "embedded")


def test_one_success_status_set() -> None:
    from moedrive.sim import scoring

    assert SUCCESS_STATUSES == ("Completed", "Perfect")
    assert scoring.SUCCESS_STATUSES is SUCCESS_STATUSES
    assert {scoring.STATUS_PERFECT, scoring.STATUS_COMPLETED} == set(SUCCESS_STATUSES)


@pytest.mark.parametrize(
    ("name", "total", "ds", "sr", "abilities", "mean"),
    [
        (
            "tcp_traj_bench2drive220_merged.json",
            220,
            59.89672074999998,
            30.0,
            [24.285714285714285, 8.88888888888889, 51.666666666666664, 40.0, 28.72340425531915],
            30.7129348193178,
        ),
        ("lead_tfv6_route24041_checkpoint.json", "file", 55.628204, 0.0, [0.0, None, None, None, None], 0.0),
        ("lead_tfv6_route2790_checkpoint.json", "file", 98.993457, 0.0, [None, None, None, 0.0, None], 0.0),
    ],
)
def test_fixture_figures_to_the_last_digit(
    name: str, total: object, ds: float, sr: float, abilities: list, mean: float
) -> None:
    """The figures the scorers gave on Bench2Drive files before the aggregation was made one (exact)."""
    result = score_results(load_results(FIXTURES / name), total)
    assert result["driving_score"] == ds
    assert result["success_rate"] == sr
    assert list(result["abilities"].values()) == abilities
    assert result["multi_ability_mean"] == mean

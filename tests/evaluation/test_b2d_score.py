"""moedrive b2d-score against real Bench2Drive results files (tests/fixtures/b2d/README.md) and hand-made ones."""

from __future__ import annotations

import copy
import json
import re
from pathlib import Path

import pytest

from moedrive.cli.b2d_score import main as cli_main
from moedrive.evaluation.b2d_score import score_results
from moedrive.evaluation.results_file import ResultsFormatError, json_depth, load_results
from moedrive.evaluation.score import (
    INFRACTION_KEYS,
    compose_route_score,
    is_success,
    make_route_record,
    outside_lanes_percentage,
    outside_route_lanes_message,
    route_abilities,
    route_status,
)

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "b2d"
TCP_MERGED = FIXTURES / "tcp_traj_bench2drive220_merged.json"
LEAD_24041 = FIXTURES / "lead_tfv6_route24041_checkpoint.json"
LEAD_2790 = FIXTURES / "lead_tfv6_route2790_checkpoint.json"


@pytest.fixture(scope="module")
def tcp() -> dict:
    return load_results(TCP_MERGED)


def _records(data: dict) -> list[dict]:
    return data["_checkpoint"]["records"]


# --- agreement with Bench2Drive's own numbers -----------------------------------------------------------------


def test_tcp_merged_matches_bench2drive_merge_script(tcp: dict) -> None:
    result = score_results(tcp, 220, "bench2drive")
    # the totals merge_route_json.py wrote into the file itself (DS 59.90 / SR 30.00 published for TCP-traj)
    assert tcp["driving score"] == pytest.approx(59.89672075000001)
    assert result["driving_score"] == pytest.approx(tcp["driving score"], abs=0.01)
    assert result["driving_score"] == pytest.approx(59.89672075, abs=1e-9)
    assert result["success_rate"] == pytest.approx(100.0 * tcp["success rate"], abs=0.01)
    assert result["success_rate"] == pytest.approx(30.0)
    assert result["routes_scored"] == tcp["eval num"] == 210
    assert result["routes_total"] == 220
    assert result["duplicates"] == {}
    assert result["unmatched_scenario_types"] == {}
    assert result["reported"]["merged_driving_score"] == pytest.approx(59.89672075)
    assert result["reported"]["merged_success_rate"] == pytest.approx(30.0)


def test_tcp_merged_abilities(tcp: dict) -> None:
    result = score_results(tcp, 220, "bench2drive")
    counts = result["ability_counts"]
    assert counts == {
        "merging": [17, 70],
        "overtaking": [4, 45],
        "emergency_brake": [31, 60],
        "give_way": [4, 10],
        "traffic_sign": [27, 94],
    }
    # Bench2Drive's published TCP-traj Emergency Brake 51.67 and Give Way 40.00 are reproduced exactly;
    # its Merging 8.89 / Overtaking 24.29 are these two values in swapped columns (see the fixture README).
    assert round(result["abilities"]["emergency_brake"], 2) == 51.67
    assert round(result["abilities"]["give_way"], 2) == 40.00
    assert round(result["abilities"]["overtaking"], 2) == 8.89
    assert round(result["abilities"]["merging"], 2) == 24.29
    assert result["abilities"]["traffic_sign"] == pytest.approx(100 * 27 / 94)
    mean = sum(result["abilities"].values()) / 5
    assert result["multi_ability_mean"] == pytest.approx(mean)


def test_leaderboard_global_record_agreement() -> None:
    for path in (LEAD_24041, LEAD_2790):
        data = load_results(path)
        own = data["_checkpoint"]["global_record"]["scores_mean"]["score_composed"]
        assert float(data["values"][0]) == pytest.approx(own)
        result = score_results(data, routes_total=data["_checkpoint"]["progress"][1])
        assert result["driving_score"] == pytest.approx(own, abs=0.01)
        assert result["reported"]["leaderboard_driving_score"] == pytest.approx(own)
        assert result["success_rate"] == 0.0  # 24041 failed; 2790 completed but went outside its lanes


def test_compose_route_score_reproduces_every_real_record(tcp: dict) -> None:
    records = _records(tcp) + [_records(load_results(p))[0] for p in (LEAD_24041, LEAD_2790)]
    assert len(records) == 212
    worst = 0.0
    for rec in records:
        ours = compose_route_score(rec["scores"]["score_route"], rec["infractions"])
        worst = max(worst, abs(ours - rec["scores"]["score_composed"]))
    # the outside-lanes percentage is stored rounded to 2 decimals in the message: at most ~0.005 points off
    assert worst < 0.01


def test_status_and_success_rule_on_real_records(tcp: dict) -> None:
    by_id = {r["route_id"]: r for r in _records(tcp)}
    assert is_success(by_id["RouteScenario_3905_rep0"])  # Completed, only min-speed infractions
    assert not is_success(by_id["RouteScenario_4937_rep0"])  # Completed with a vehicle collision
    assert not is_success(by_id["RouteScenario_3074_rep0"])  # Failed - TickRuntime, no infraction
    assert not is_success(by_id["RouteScenario_27515_rep0"])  # Completed, 2.04 % outside lanes
    for rec in _records(tcp):
        infractions = dict(rec["infractions"])
        # the excerpt dropped the min-speed messages (they decide Completed vs Perfect): put back as many
        infractions["min_speed_infractions"] = ["trimmed"] * rec["_trimmed_min_speed_infractions"]
        assert sum(len(v) for v in infractions.values()) == rec["num_infractions"]
        failure = rec["status"].partition(" - ")[2]
        assert route_status(rec["scores"]["score_route"], infractions, failure) == rec["status"]


# --- hand-computed penalties ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("key", "factor"),
    [
        ("collisions_pedestrian", 0.5),
        ("collisions_vehicle", 0.6),
        ("collisions_layout", 0.65),
        ("red_light", 0.7),
        ("stop_infraction", 0.8),
        ("scenario_timeouts", 0.7),
        ("yield_emergency_vehicle_infractions", 0.7),
    ],
)
def test_penalty_factors(key: str, factor: float) -> None:
    assert compose_route_score(100, {key: ["event"]}) == pytest.approx(100 * factor)
    assert compose_route_score(80, {key: ["a", "b"]}) == pytest.approx(80 * factor**2)


def test_unpenalised_and_outside_lanes() -> None:
    free = {
        "min_speed_infractions": ["x"] * 7,
        "route_dev": ["d"],
        "vehicle_blocked": ["b"],
        "route_timeout": ["t"],
    }
    assert compose_route_score(42.5, free) == 42.5
    msg = outside_route_lanes_message(12.3456, 9.4321)
    assert msg == "Agent went outside its route lanes for about 12.346 meters (9.43% of the completed route)"
    assert outside_lanes_percentage(msg) == 9.43
    assert outside_lanes_percentage(25) == 25.0
    mixed = {"collisions_vehicle": ["c"], "red_light": ["r"], "outside_route_lanes": [msg]}
    assert compose_route_score(100, mixed) == pytest.approx(100 * 0.6 * 0.7 * (1 - 0.0943))
    assert compose_route_score(0, mixed) == 0.0


def test_compose_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="unknown infraction key 'collision'"):
        compose_route_score(100, {"collision": ["x"]})
    with pytest.raises(ValueError, match=r"route_completion_pct must be in \[0, 100\]"):
        compose_route_score(101, {})
    with pytest.raises(ValueError, match="cannot read the percentage"):
        compose_route_score(100, {"outside_route_lanes": ["went off the road"]})
    with pytest.raises(ValueError, match=r"must be a list of events"):
        compose_route_score(100, {"red_light": "ran a light"})


def test_make_route_record_roundtrip() -> None:
    rec = make_route_record(
        "RouteScenario_7_rep0", "SimCutIn_2", 100.0, {"collisions_vehicle": ["hit"]}, town_name="sim"
    )
    assert rec["status"] == "Completed"
    assert rec["scores"] == {"score_route": 100.0, "score_penalty": 0.6, "score_composed": 60.0}
    assert set(rec["infractions"]) == set(INFRACTION_KEYS)
    assert rec["town_name"] == "sim"
    assert make_route_record("R_1_rep0", "SimCutIn", 100.0)["status"] == "Perfect"
    failed = make_route_record(
        "R_2_rep0", "SimCutIn", 37.5, {"vehicle_blocked": ["stuck"]}, "Agent got blocked"
    )
    assert failed["status"] == "Failed - Agent got blocked"
    assert failed["scores"]["score_composed"] == 37.5
    assert not is_success(failed)
    assert is_success(make_route_record("R_3_rep0", "SimCutIn", 100.0, {"min_speed_infractions": ["slow"]}))


# --- totals, abilities, duplicates ----------------------------------------------------------------------------


def _results(*records: dict) -> dict:
    return {"_checkpoint": {"records": list(records)}}


def test_missing_routes_count_as_zero_and_auto_total() -> None:
    a = make_route_record("RouteScenario_1_rep0", "Accident_1", 100.0)
    b = make_route_record("RouteScenario_2_rep0", "InvadingTurn_1", 50.0, {}, "Agent got blocked")
    data = _results(a, b)
    full = score_results(data, 220, "bench2drive")
    assert full["driving_score"] == pytest.approx(150 / 220)
    assert full["success_rate"] == pytest.approx(100 / 220)
    own = score_results(data, None, "bench2drive")
    assert own["routes_total"] == 2
    assert own["driving_score"] == pytest.approx(75.0)
    assert own["success_rate"] == pytest.approx(50.0)
    assert own["abilities"] == {
        "merging": None,
        "overtaking": 100.0,
        "emergency_brake": None,
        "give_way": 0.0,
        "traffic_sign": None,
    }
    assert own["multi_ability_mean"] == pytest.approx(50.0)


def test_route_counted_once_per_ability() -> None:
    # BlockedIntersection is in both Emergency Brake and Traffic Signs; PedestrianCrossing as well
    assert route_abilities("BlockedIntersection_1") == ("emergency_brake", "traffic_sign")
    assert route_abilities("SequentialLaneChange_1") == ("merging",)
    assert route_abilities("T_Junction_1") == ("traffic_sign",)
    assert route_abilities("LaneChange_1") == ()  # the training name is not a closed-loop route type
    data = _results(make_route_record("RouteScenario_9_rep0", "PedestrianCrossing_1", 100.0))
    result = score_results(data, None)
    assert result["ability_counts"]["emergency_brake"] == [1, 1]
    assert result["ability_counts"]["traffic_sign"] == [1, 1]
    assert result["ability_counts"]["merging"] == [0, 0]


def test_embedded_abilities() -> None:
    data = _results(
        make_route_record("RouteScenario_1_rep0", "SimCutIn_1", 100.0),
        make_route_record("RouteScenario_2_rep0", "SimRoundabout", 100.0, {"collisions_vehicle": ["x"]}),
        make_route_record("RouteScenario_3_rep0", "SimTrafficLight_4", 100.0),
    )
    result = score_results(data, None, "embedded")
    assert result["ability_counts"] == {
        "merging": [1, 1],
        "overtaking": [0, 0],
        "emergency_brake": [0, 0],
        "give_way": [0, 1],
        "traffic_sign": [1, 1],
    }
    assert result["multi_ability_mean"] == pytest.approx((100 + 0 + 100) / 3)
    bad = _results(make_route_record("RouteScenario_4_rep0", "Accident_1", 100.0))
    with pytest.raises(ResultsFormatError, match="not an embedded-simulator scenario type"):
        score_results(bad, None, "embedded")


def test_duplicates_policies_reported(tcp: dict) -> None:
    data = copy.deepcopy(tcp)
    records = _records(data)
    rerun = copy.deepcopy(next(r for r in records if r["route_id"] == "RouteScenario_3074_rep0"))
    rerun.update(
        status="Completed", scores={"score_route": 100, "score_penalty": 1.0, "score_composed": 100.0}
    )
    records.append(rerun)  # a resumed run that finished the route this time (synthetic copy of a real record)
    base = sum(r["scores"]["score_composed"] for r in _records(tcp))
    last = score_results(data, 220)
    assert last["duplicates"] == {"RouteScenario_3074_rep0": 2}
    assert last["routes_scored"] == 210
    assert last["driving_score"] == pytest.approx((base - 57.56 + 100.0) / 220)
    assert last["success_rate"] == pytest.approx(100 * 67 / 220)
    first = score_results(data, 220, duplicates="first")
    assert first["driving_score"] == pytest.approx(base / 220)
    assert first["success_rate"] == pytest.approx(30.0)
    every = score_results(data, 220, duplicates="all")  # merge_route_json.py: every record counts
    assert every["routes_scored"] == 211
    assert every["driving_score"] == pytest.approx((base + 100.0) / 220)
    with pytest.raises(ValueError, match="unknown duplicates policy"):
        score_results(data, 220, duplicates="newest")


def test_more_routes_than_total_is_an_error() -> None:
    data = _results(*(make_route_record(f"RouteScenario_{i}_rep0", "Accident_1", 100.0) for i in range(3)))
    with pytest.raises(ResultsFormatError, match=r"3 route records but the total is 2 routes \(given\)"):
        score_results(data, 2)


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: d.pop("_checkpoint"), "missing key '_checkpoint'"),
        (lambda d: d["_checkpoint"].pop("records"), r"missing key '_checkpoint.records'"),
        (lambda d: d["_checkpoint"]["records"][0].pop("route_id"), r"records\[0\]: missing key 'route_id'"),
        (lambda d: d["_checkpoint"]["records"][0].pop("scenario_name"), "missing key 'scenario_name'"),
        (lambda d: d["_checkpoint"]["records"][0]["scores"].pop("score_composed"), "scores.score_composed"),
        (
            lambda d: d["_checkpoint"]["records"][0].update(scores={"score_composed": "60"}),
            "must be a number",
        ),
        (lambda d: d["_checkpoint"]["records"][0].update(infractions=None), "missing key 'infractions'"),
        (
            lambda d: d["_checkpoint"]["records"][0]["infractions"].update(red_light="x"),
            "infractions.red_light",
        ),
    ],
)
def test_malformed_results_name_the_key(tcp: dict, mutate, message: str) -> None:
    data = copy.deepcopy(tcp)
    mutate(data)
    with pytest.raises(ResultsFormatError, match=message):
        score_results(data, 220, source="f.json")


# --- command line ---------------------------------------------------------------------------------------------


def test_cli_json_and_report(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "scores.json"
    assert cli_main([str(TCP_MERGED), "--json", str(out)]) == 0
    printed = capsys.readouterr()
    assert "Driving Score         59.90" in printed.out
    assert "Success Rate          30.00" in printed.out
    assert "10 of 220 routes have no record" in printed.err
    written = json.loads(out.read_text())
    assert set(written) >= {
        "driving_score", "success_rate", "abilities", "multi_ability_mean", "routes_scored", "routes_total",
    }  # fmt: skip
    assert set(written["abilities"]) == {
        "merging",
        "overtaking",
        "emergency_brake",
        "give_way",
        "traffic_sign",
    }
    assert written["driving_score"] == pytest.approx(59.89672075)


def test_cli_directory_of_split_files(tmp_path: Path, tcp: dict, capsys: pytest.CaptureFixture[str]) -> None:
    records = _records(tcp)
    for i in range(3):  # what a 3-process evaluation leaves behind
        part = {"_checkpoint": {"records": records[i::3]}}
        (tmp_path / f"eval_bench2drive220_{i}.json").write_text(json.dumps(part))
    (tmp_path / "merged.json").write_text(json.dumps(tcp))  # skipped in a directory, as merge_route_json does
    out = tmp_path / "o" / "s.json"
    assert cli_main([str(tmp_path), "--json", str(out)]) == 0
    written = json.loads(out.read_text())
    assert written["routes_scored"] == 210
    assert written["driving_score"] == pytest.approx(59.89672075)
    assert len(written["sources"]) == 3


def test_cli_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text('{"records": []}')
    assert cli_main([str(bad)]) == 2
    assert "missing key '_checkpoint'" in capsys.readouterr().err
    bad.write_text("{not json")
    assert cli_main([str(bad)]) == 2
    assert "not valid JSON" in capsys.readouterr().err
    assert cli_main([str(tmp_path / "absent.json")]) == 2
    assert "cannot read" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli_main([str(TCP_MERGED), "--routes-total", "0"])


def _moedrive_error(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str]:
    """``moedrive b2d-score ...`` in this process: its exit status and its one stderr line."""
    from moedrive.cli.main import main

    status = main(["b2d-score", *argv])
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return status, lines[0]


def _one_route(score: object = 50.0) -> dict:
    record = make_route_record("RouteScenario_1_rep0", "Accident_1", 100.0)
    record["scores"]["score_composed"] = score
    return {"_checkpoint": {"records": [record], "progress": [1, 1]}}


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[1, 2]", "a results file is a JSON object (with _checkpoint.records), got a JSON array"),
        ('"text"', "a results file is a JSON object (with _checkpoint.records), got a JSON string"),
        ("[" * 100_000 + "]" * 100_000, "nested 100000 levels deep; a results file nests at most 64"),
        ('{"_checkpoint": ' + '{"a": ' * 5000 + "1" + "}" * 5001, "nested 5001 levels deep"),
        (
            json.dumps(_one_route(10**400)),
            "number 100000000000...0000 (401 characters) has more than 30 digits",
        ),
        (
            json.dumps(_one_route(50.0)).replace("50.0", "1e400"),
            "number 1e400 is outside the range of a float",
        ),
        (json.dumps(_one_route(50.0)).replace("50.0", "NaN"), "NaN is not a JSON number"),
        (json.dumps(_one_route(50.0)).replace("[1, 1]", "[1, 1e400]"), "number 1e400 is outside the range"),
    ],
    ids=[
        "top-level list",
        "top-level string",
        "deep arrays",
        "deep objects",
        "10**400",
        "1e400",
        "NaN",
        "progress",
    ],
)
def test_hostile_results_files_end_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, message: str
) -> None:
    path = tmp_path / "results.json"
    path.write_text(text)
    status, line = _moedrive_error(capsys, str(path), "--json", str(tmp_path / "out.json"))
    assert status == 2
    assert line.startswith(f"moedrive b2d-score: error: {path}: ") and message in line, line
    assert not (tmp_path / "out.json").exists()


def test_json_depth_ignores_brackets_inside_strings() -> None:
    assert json_depth('{"a": [1, {"b": "[[[{{ \\" ]"}]}') == 3
    assert json_depth("[]") == 1 and json_depth("7") == 0


def test_json_out_that_is_a_folder_is_refused_before_scoring(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    status, line = _moedrive_error(capsys, str(TCP_MERGED), "--json", str(tmp_path))
    assert status == 2
    assert line == (
        f"moedrive b2d-score: error: --json {tmp_path}: is a folder; give a file name such as "
        f"{tmp_path / 'scores.json'}"
    )


def test_json_out_on_a_full_disk_keeps_the_previous_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import errno
    import io

    from moedrive import runs
    from moedrive.cli.main import main

    out = tmp_path / "scores.json"
    assert main(["b2d-score", str(TCP_MERGED), "--json", str(out)]) == 0
    capsys.readouterr()
    before = out.read_bytes()

    class FullDisk(io.FileIO):
        def write(self, data):
            super().write(data[:4096])  # 4 KB land, then the disk is full (the reproduction)
            raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(runs, "open", lambda path, mode="r", *a, **k: FullDisk(path, "wb"), raising=False)
    status, line = _moedrive_error(capsys, str(TCP_MERGED), "--routes-total", "auto", "--json", str(out))
    assert status == 1
    assert line == (
        f"moedrive b2d-score: error: could not write scores {out}: No space left on device; "
        "the previous scores.json is kept"
    )
    assert out.read_bytes() == before and json.loads(before)["routes_total"] == 220
    assert [p.name for p in tmp_path.iterdir()] == ["scores.json"]  # no temp file left


# --- the total: the routes the file was driven from -----------------------------------------------------------


@pytest.fixture(scope="module")
def embedded_100(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[float], int]:
    """A 100-route results file written by ``moedrive drive``'s own writer (``evaluate_suite``), with the routes
    themselves made up (driving 100 routes would take minutes): (path, composed scores, successes)."""
    import moedrive.sim.closed_loop as closed_loop
    from moedrive.sim.scenarios import SCENARIO_TYPES, suite

    def fake_route(spec, policy, config=None, index=0, **_):
        k = spec.route_id % 10000
        infractions = {"collisions_vehicle": ["hit"]} if k % 4 == 1 else {}
        completion = 100.0 if k % 3 else 40.0 + 5 * (spec.route_id // 10000)
        rec = make_route_record(f"RouteScenario_{spec.route_id}_rep0", spec.sim_type, completion, infractions)
        rec.update(index=index, meta={"driven_m": 100.0, "route_length": 120.0})
        return rec

    routes = suite(10, first_index=500, types=SCENARIO_TYPES[:10])  # ten types x 10 routes
    assert len(routes) == 100
    out = tmp_path_factory.mktemp("drive") / "r.json"
    mp = pytest.MonkeyPatch()
    mp.setattr(closed_loop, "run_route", fake_route)
    try:
        data = closed_loop.evaluate_suite(lambda: None, routes, out, progress=False)
    finally:
        mp.undo()
    composed = [r["scores"]["score_composed"] for r in data["_checkpoint"]["records"]]
    successes = sum(is_success(r) for r in data["_checkpoint"]["records"])
    assert data["_checkpoint"]["progress"] == [100, 100]
    return out, composed, successes


def test_embedded_file_scores_the_mean_over_its_own_routes(
    embedded_100: tuple[Path, list[float], int], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path, composed, successes = embedded_100
    mean = sum(composed) / 100
    assert 60.0 < mean < 95.0 and 0 < successes < 100
    result = score_results(load_results(path), abilities="embedded")  # default: the file's progress
    assert result["routes_total"] == 100 and result["routes_total_origin"] == "_checkpoint.progress"
    assert result["driving_score"] == pytest.approx(mean)
    assert result["success_rate"] == pytest.approx(successes)
    out = tmp_path / "s.json"
    assert cli_main([str(path), "--abilities", "embedded", "--json", str(out)]) == 0
    printed = capsys.readouterr()
    assert f"Driving Score        {mean:6.2f}  (sum / 100 routes)" in printed.out
    assert "routes scored        100 of 100 (total: _checkpoint.progress" in printed.out
    assert "count as zero" not in printed.err
    written = json.loads(out.read_text())
    assert written["routes_total"] == 100 and written["routes_total_origin"] == "_checkpoint.progress"
    assert written["driving_score"] == pytest.approx(mean)


def test_progress_of_220_divides_by_220_and_routes_total_overrides(
    embedded_100: tuple[Path, list[float], int], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path, composed, successes = embedded_100
    data = load_results(path)
    data["_checkpoint"]["progress"] = [100, 220]  # a Bench2Drive run that stopped after 100 of its 220 routes
    partial = tmp_path / "partial.json"
    partial.write_text(json.dumps(data))
    assert score_results(data, abilities="embedded")["driving_score"] == pytest.approx(sum(composed) / 220)
    out = tmp_path / "s.json"
    assert cli_main([str(partial), "--abilities", "embedded", "--json", str(out)]) == 0
    printed = capsys.readouterr()
    assert "routes scored        100 of 220" in printed.out
    assert "120 of 220 routes have no record and count as zero" in printed.err
    assert json.loads(out.read_text())["routes_total"] == 220
    # --routes-total wins over the file; 'auto' divides by the records
    assert (
        cli_main([str(partial), "--abilities", "embedded", "--routes-total", "250", "--json", str(out)]) == 0
    )
    written = json.loads(out.read_text())
    assert written["routes_total"] == 250 and written["routes_total_origin"] == "given"
    assert written["driving_score"] == pytest.approx(sum(composed) / 250)
    assert "(sum / 250 routes)" in capsys.readouterr().out
    assert (
        cli_main([str(partial), "--abilities", "embedded", "--routes-total", "auto", "--json", str(out)]) == 0
    )
    written = json.loads(out.read_text())
    assert written["routes_total"] == 100 and written["routes_total_origin"] == "routes scored"
    assert written["success_rate"] == pytest.approx(successes)


def test_split_files_sum_their_progress(
    tcp: dict, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    records = _records(tcp)  # 210 records of a 220-route run, split the way a 3-GPU evaluation writes them
    for i, (chunk, total) in enumerate(((records[:70], 73), (records[70:140], 73), (records[140:], 74))):
        part = {"_checkpoint": {"records": chunk, "progress": [len(chunk), total]}}
        (tmp_path / f"eval_{i}.json").write_text(json.dumps(part))
    out = tmp_path / "scores" / "s.json"
    assert cli_main([str(tmp_path), "--json", str(out)]) == 0
    written = json.loads(out.read_text())
    assert written["routes_total"] == 220 and written["routes_total_origin"] == "_checkpoint.progress"
    assert written["driving_score"] == pytest.approx(59.89672075)
    assert "not Bench2Drive's" not in capsys.readouterr().err
    (tmp_path / "eval_1.json").rename(tmp_path / "elsewhere.txt")  # a part's file went missing: warned
    assert cli_main([str(tmp_path)]) == 0  # 2 of the 3 files
    assert (
        "2 files' _checkpoint.progress totals sum to 147 routes, not Bench2Drive's 220"
        in capsys.readouterr().err
    )
    (tmp_path / "elsewhere.txt").rename(tmp_path / "eval_1.json")
    # one of the three without a progress: the total is unknown, unless given
    (tmp_path / "eval_1.json").write_text(json.dumps({"_checkpoint": {"records": records[70:140]}}))
    capsys.readouterr()
    assert cli_main([str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "eval_1.json: no '_checkpoint.progress'" in err and "--routes-total N" in err
    assert cli_main([str(tmp_path), "--routes-total", "220", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["driving_score"] == pytest.approx(59.89672075)


@pytest.mark.parametrize(
    ("progress", "argv", "message"),
    [
        ([80, 80], [], r"100 route records but the total is 80 routes \(_checkpoint.progress\)"),
        (None, ["--routes-total", "60"], r"100 route records but the total is 60 routes \(given\)"),
        ([120, 100], [], r"'_checkpoint.progress' must be \[done, total\].*got \[120, 100\]"),
        (["a", 100], [], r"'_checkpoint.progress' must be \[done, total\]"),
    ],
)
def test_contradictory_totals_are_one_line_errors(
    embedded_100: tuple[Path, list[float], int],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    progress: list | None,
    argv: list[str],
    message: str,
) -> None:
    data = load_results(embedded_100[0])
    if progress is not None:
        data["_checkpoint"]["progress"] = progress
    path = tmp_path / "r.json"
    path.write_text(json.dumps(data))
    assert cli_main([str(path), "--abilities", "embedded", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("moedrive b2d-score: error: ")
    assert re.search(message, err), err

"""The forced rows and the closed-loop expert x subset matrix, from hand-made records whose successes are known;
which models get which forced rows; their closed-loop tasks."""

from __future__ import annotations

from pathlib import Path

import pytest

from moedrive.evaluation.score import make_route_record
from moedrive.sim.scenarios import SCENARIO_TYPES, suite
from moedrive.study.forced import forced_kinds, forced_label, forced_lines, forced_models, forced_rows
from moedrive.study.report import scenario_type_rows
from moedrive.study.stats import model_label
from moedrive.subsets import SUBSETS

ROUTES = suite(2, first_index=2000, types=SCENARIO_TYPES[:10])  # 20 routes, 2 per type of the first ten
TYPES = [r.sim_type for r in ROUTES]


def _records(won: set[str], half: set[str] = frozenset()) -> list[dict]:
    """Every route of the types in ``won`` a success, one of the two of the types in ``half``, the rest 50%."""
    out, seen = [], set()
    for i, spec in enumerate(ROUTES):
        first = spec.sim_type not in seen
        seen.add(spec.sim_type)
        success = spec.sim_type in won or (spec.sim_type in half and first)
        out.append(
            make_route_record(
                route_id=f"RouteScenario_{spec.route_id}_rep0",
                scenario_name=spec.sim_type,
                route_completion_pct=100.0 if success else 50.0,
                infractions={},
                index=i,
            )
        )
    return out


def test_forced_rows_per_type_and_per_subset_are_the_records_successes():
    everything = set(TYPES)
    records = {}
    for seed in (0, 1):
        records[model_label("single_expert", seed)] = _records(everything)
        # routed GEMINUS loses the on-ramp; its scene expert wins it on seed 0 only; its Global Expert wins all
        records[model_label("geminus", seed)] = _records(everything - {"SimOnRampMerge"})
        won = everything if seed == 0 else everything - {"SimOnRampMerge"}
        records[forced_label("geminus", seed, "scene")] = _records(won)
        records[forced_label("geminus", seed, "global")] = _records(everything - {"SimCutIn"}, {"SimCutIn"})
    for variant in ("single_expert", "geminus"):
        records[model_label(variant, 2)] = _records(everything)  # seed 2: not forced
    l2 = {"mean": {"merging": {"global": 1.0, "merging": 0.8}}}
    types = scenario_type_rows(records, ["single_expert", "geminus"], [0, 1, 2])
    forced, matrix = forced_rows(records, types, [0, 1, 2], l2)
    assert forced["seeds"] == [0, 1] and list(forced["rows"]) == ["geminus"]
    ramp = forced["rows"]["geminus"]["SimOnRampMerge"]
    assert ramp["routed"] == {"mean": 0.0, "per_seed": [0.0, 0.0]}
    assert ramp["scene"] == {"mean": 50.0, "per_seed": [100.0, 0.0]}
    assert ramp["global"]["per_seed"] == [100.0, 100.0] and ramp["single_expert"]["mean"] == 100.0
    assert forced["rows"]["geminus"]["SimCutIn"]["global"]["per_seed"] == [50.0, 50.0]
    merging = {column: row["merging"] for column, row in matrix["closed_loop_success"]["geminus"].items()}
    # the subset is the mean of its two types: on-ramp and cut-in
    assert merging == {"routed": 50.0, "scene": 75.0, "global": 75.0, "single_expert": 100.0}
    assert matrix["closed_loop_success"]["geminus"]["routed"]["overtaking"] == 100.0
    assert set(matrix["closed_loop_success"]["geminus"]["scene"]) == set(SUBSETS)
    assert matrix["open_loop_l2"] == l2["mean"] and matrix["seeds"] == [0, 1]
    text = "\n".join(forced_lines({"forced": forced, "expert_matrix": matrix}))
    assert "| SimOnRampMerge | 0 (0/0) | 50 (100/0) | 100 (100/100) | 100 (100/100) |" in text
    assert "| scene expert forced | 75 |" in text


def test_no_forced_model_gives_no_rows_and_the_open_loop_half_alone():
    records = {model_label("geminus", 0): _records(set(TYPES))}
    types = scenario_type_rows(records, ["geminus"], [0])
    forced, matrix = forced_rows(records, types, [0], {"mean": {"merging": {"global": 1.0}}})
    assert forced is None and matrix == {
        "seeds": [], "closed_loop_success": {}, "open_loop_l2": {"merging": {"global": 1.0}},
    }  # fmt: skip
    assert forced_rows(records, types, [0], None) == (None, None)
    assert forced_lines({"forced": None}) == []


def test_which_models_get_forced_rows_and_their_closed_loop_tasks(tmp_path: Path):
    from moedrive.study.cli import closed_loop_tasks, parse_args

    assert forced_kinds(["global", *SUBSETS]) == ["scene", "global"]
    assert forced_kinds(list(SUBSETS)) == ["scene"]
    assert forced_kinds(["global"]) == [] and forced_kinds([f"expert_{i}" for i in range(5)]) == []
    experts = {
        "single_expert": ["global"],
        "vanilla_moe": [f"expert_{i}" for i in range(5)],
        "scenario_moe": list(SUBSETS),
        "geminus": ["global", *SUBSETS],
    }
    runs = {(v, s): tmp_path / f"{v}-{s}" for v in experts for s in (0, 1)}
    open_loop = {(v, s): {"expert_utilization": dict.fromkeys(experts[v], 0.1)} for v, s in runs}
    models = forced_models(runs, open_loop, [1])
    assert [(m["label"], m["force_expert"]) for m in models] == [
        ("scenario_moe,seed=1,forced=scene", "scene"),
        ("geminus,seed=1,forced=scene", "scene"),
        ("geminus,seed=1,forced=global", "global"),
    ]
    assert models[0]["ckpt"] == str(tmp_path / "scenario_moe-1" / "checkpoints" / "last.ckpt")

    args = parse_args(["--routes-per-type", "1", "--forced-seeds", "1", "--taus", "", "--no-references"])
    tasks, _, model_routes, same_as = closed_loop_tasks(args, runs, tmp_path / "loop", {}, open_loop)
    assert same_as == {}  # no tau-0 drive to share
    labels = list(model_routes)
    assert labels[-3:] == [m["label"] for m in models] and len(tasks) == len(SCENARIO_TYPES) * len(labels)
    scene = [t for t in tasks if t.get("force_expert") == "scene" and t["label"].startswith("geminus")]
    assert len(scene) == len(SCENARIO_TYPES) == 11 and all(
        len(t["routes"]) == 1 and t["batch"] == 10 for t in scene
    )
    assert scene[0]["out_json"] == str(tmp_path / "loop" / "geminus,seed=1,forced=scene" / f"{TYPES[0]}.json")
    with pytest.raises(SystemExit):
        parse_args(["--seeds", "0,1", "--forced-seeds", "2"])


def test_a_forced_task_has_its_own_fingerprint_and_job():
    from moedrive.pipeline import stages

    route = [{"sim_type": "SimCutIn", "seed": 1, "route_id": 3}]
    routed = {"kind": "planner", "tau": None, "routes": route, "batch": 10}
    forced = {**routed, "force_expert": "scene"}
    assert "force_expert" not in stages.fingerprint(routed)  # earlier results files stay reusable
    assert stages.fingerprint(forced)["force_expert"] == "scene"
    jobs = stages.pack([routed, {**routed}, forced, {**forced}])
    assert [len(job["parts"]) for job in jobs] == [2, 2]  # never one lock-step batch across the two
    fast = {**routed, "runtime": {"channels_last": True}}  # another layout: other rounding, its own job
    assert stages.fingerprint(fast)["runtime"] == {"channels_last": True}
    assert "runtime" not in stages.fingerprint(routed)
    assert [len(job["parts"]) for job in stages.pack([routed, fast])] == [1, 1]


def test_the_estimate_counts_the_forced_routes():
    from moedrive.study.cli import parse_args
    from moedrive.study.plan import estimate_minutes

    without = estimate_minutes(parse_args(["--forced-seeds", "", "--epochs", "5"]))["closed loop"]
    default = estimate_minutes(parse_args(["--epochs", "5"]))["closed loop"]
    with_two = estimate_minutes(parse_args(["--epochs", "5", "--forced-seeds", "0,1"]))["closed loop"]
    n_runs, n_tau, refs = 20, 2, 0.6 + 0.2  # the default study: 4 x 5 fits, 2 taus on 1 seed, the references
    per_planner = without / (n_runs + n_tau + refs / 0.7)
    # the default forced seed 0: ScenarioMoE scene + GEMINUS scene; its forced global is its tau-0 drive (same_as)
    assert default == pytest.approx(without + 2 * per_planner)
    # 2 seeds x (ScenarioMoE scene + GEMINUS x 2), less seed 0's forced global
    assert with_two == pytest.approx(without + 5 * per_planner)
    no_zero = estimate_minutes(parse_args(["--epochs", "5", "--taus", "1.01", "--forced-seeds", "0,1"]))
    assert no_zero["closed loop"] == pytest.approx(without + 6 * per_planner - per_planner)  # one tau fewer


def test_the_forced_global_row_of_a_seed_driven_at_tau_zero_is_that_drive(tmp_path: Path):
    from moedrive.study.cli import closed_loop_tasks, parse_args

    runs = {("geminus", s): tmp_path / f"geminus-{s}" for s in (0, 1)}
    open_loop = {key: {"expert_utilization": dict.fromkeys(["global", *SUBSETS], 0.1)} for key in runs}
    args = parse_args(["--routes-per-type", "1", "--seeds", "0,1", "--forced-seeds", "0,1", "--taus", "0.0,1.01",
                       "--tau-seeds", "1", "--no-references", "--variants", "geminus"])  # fmt: skip
    tasks, routes, model_routes, same_as = closed_loop_tasks(
        args, runs, tmp_path / "loop", {0: 0.5, 1: 0.5}, open_loop
    )
    assert same_as == {"geminus,seed=0,forced=global": "geminus,seed=0,tau=0"}  # seed 1 has no tau-0 drive
    driven = {t["label"] for t in tasks}
    assert "geminus,seed=0,forced=global" not in driven and "geminus,seed=1,forced=global" in driven
    assert "geminus,seed=0,tau=0" in driven and "geminus,seed=0,forced=scene" in driven
    assert all(t["runtime"] == {"channels_last": True} for t in tasks)  # the study's fits' layout (RUNTIME)
    assert model_routes["geminus,seed=0,forced=global"] == model_routes["geminus,seed=0,tau=0"] == routes
    # a model trained at tau 0: its own run is the drive
    _, _, _, same_as = closed_loop_tasks(args, runs, tmp_path / "loop", {0: 0.0, 1: 0.0}, open_loop)
    assert same_as == {
        "geminus,seed=0,forced=global": "geminus,seed=0",
        "geminus,seed=1,forced=global": "geminus,seed=1",
    }

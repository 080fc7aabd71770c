"""The one-subset control (moedrive.study.controls): options, the fits it asks for, its closed-loop tasks over
its subset's types only, and its rows in report.json / report.md (no training, no driving)."""

from __future__ import annotations

import numpy as np
import pytest

from moedrive.evaluation.score import make_route_record
from moedrive.sim.scenarios import SCENARIO_TYPES, suite
from moedrive.study import cli, controls
from moedrive.study.stats import model_label
from moedrive.subsets import embedded_subset

MERGING_TYPES = [t for t in SCENARIO_TYPES if embedded_subset(t) == "merging"]


def test_options(capsys):
    args = cli.parse_args(["--subset-controls", "merging,give_way"])
    assert (
        args.subset_control_list == ["merging", "give_way"] and cli.parse_args([]).subset_control_list == []
    )
    for argv, message in (
        (["--subset-controls", "merge"], "subset names, each once"),
        (["--subset-controls", "merging,merging"], "subset names, each once"),
        (["--subset-controls", "merging", "--variants", "geminus"], "needs single_expert among --variants"),
        (["--subset-controls", "merging", "--forced-seeds", ""], "one or more --forced-seeds"),
    ):
        with pytest.raises(SystemExit) as exc:
            cli.parse_args(argv)
        assert exc.value.code == 2 and message in capsys.readouterr().err


def test_the_estimate_counts_the_controls():
    from moedrive.study import plan

    base = cli.parse_args(["--epochs", "5"])
    with_control = cli.parse_args(["--epochs", "5", "--subset-controls", "merging"])
    one_fit = plan.estimate_minutes(cli.parse_args(["--epochs", "5", "--seeds", "0", "--variants", "single_expert",
                                                     "--taus", "", "--forced-seeds", ""]))["train"]  # fmt: skip
    a, b = plan.estimate_minutes(base), plan.estimate_minutes(with_control)
    assert b["train"] - a["train"] == pytest.approx(one_fit)  # a fit per forced seed (the default: 0)
    routes = len(MERGING_TYPES) * base.routes_per_type  # 1 forced seed x the merging types x their routes
    assert b["closed loop"] - a["closed loop"] == pytest.approx(routes * plan.ROUTE_CPU_S["planner"] / 2 / 60)


def test_the_control_fits_train_on_their_subset_only(tmp_path):
    calls = []

    def fake_train(args, data_dir, runs_dir, variants, seeds, epochs):
        calls.append((args.fit_override, runs_dir, variants, seeds, epochs))
        return {(v, s): runs_dir / f"{v},{s}" for v in variants for s in seeds}

    args = cli.parse_args(
        ["--subset-controls", "merging,give_way", "--forced-seeds", "0,1", "--fit-override", "x=1"]
    )
    fits = controls.train_controls(args, tmp_path / "data", tmp_path, 10, fake_train)
    assert [c[0] for c in calls] == [
        ["x=1", "data.dataset.subsets=[merging]"],
        ["x=1", "data.dataset.subsets=[give_way]"],
    ]
    assert [c[1] for c in calls] == [tmp_path / "controls/merging/e10", tmp_path / "controls/give_way/e10"]
    assert all(c[2] == ["single_expert"] and c[3] == [0, 1] and c[4] == 10 for c in calls)
    assert args.fit_override == ["x=1"]  # the study's own fits keep their overrides
    assert sorted(fits) == [("give_way", 0), ("give_way", 1), ("merging", 0), ("merging", 1)]


def test_a_control_drives_its_subsets_types_only(tmp_path):
    args = cli.parse_args(["--routes-per-type", "2", "--forced-seeds", "1", "--taus", "", "--no-references",
                           "--subset-controls", "merging"])  # fmt: skip
    runs = {("single_expert", s): tmp_path / f"se-{s}" for s in (0, 1)}
    fits = {("merging", 1): tmp_path / "control"}
    tasks, routes, model_routes, _ = cli.closed_loop_tasks(args, runs, tmp_path / "loop", {}, None, fits)
    label = controls.control_label(1, "merging")
    mine = [t for t in tasks if t["label"] == label]
    assert sorted(t["key"][1] for t in mine) == sorted(MERGING_TYPES) and len(MERGING_TYPES) >= 2
    assert mine[0]["ckpt"] == str(tmp_path / "control" / "checkpoints" / "last.ckpt")
    assert [r.sim_type for r in model_routes[label]] == [
        r.sim_type for r in routes if r.sim_type in MERGING_TYPES
    ]
    assert len(model_routes[model_label("single_expert", 0)]) == len(routes) == 2 * len(SCENARIO_TYPES)


def test_control_rows_and_their_table():
    routes = [r for r in suite(2, first_index=2000) if r.sim_type in MERGING_TYPES]

    def records(completions):
        return [
            make_route_record(route_id=f"RouteScenario_{r.route_id}_rep0", scenario_name=r.sim_type,
                              route_completion_pct=float(c), infractions={}, index=i)
            for i, (r, c) in enumerate(zip(routes, completions))
        ]  # fmt: skip

    n = len(routes)
    recs = {controls.control_label(0, "merging"): records(np.full(n, 50.0)),
            controls.control_label(1, "merging"): records([100.0] * 2 + [50.0] * (n - 2))}  # fmt: skip
    first = routes[0].sim_type
    scenario_types = {
        "single_expert": {t: {"success_rate_per_seed": [90.0, 80.0, 70.0]} for t in MERGING_TYPES}
    }
    out = controls.control_rows(recs, scenario_types, [0, 1, 2], ["merging"])  # seed 2: no control
    cell = out["rows"]["merging"][first]
    assert out["seeds"] == [0, 1] and set(out["rows"]["merging"]) == set(MERGING_TYPES)
    assert cell["one_subset"] == {
        "mean": 50.0,
        "per_seed": [0.0, 100.0],
    }  # seed 1 completed both routes of it
    assert cell["single_expert"] == {"mean": 85.0, "per_seed": [90.0, 80.0]}  # seeds 0 and 1 of three
    text = "\n".join(controls.control_lines(out))
    assert f"| merging | {first} | 85 (90/80) | 50 (0/100) |" in text
    assert controls.control_rows(recs, scenario_types, [0, 1, 2], []) is None
    assert controls.control_lines(None) == []

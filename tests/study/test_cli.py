"""``moedrive study`` options, its plan and its reuse rule for trained runs (no training, no driving)."""

from __future__ import annotations

import json

import pytest

from moedrive.study import cli, plan, training


def test_bad_options_end_in_one_line(capsys):
    for argv, message in (
        (["--variants", "nope"], "unknown experiment 'nope'"),
        (["--seeds", "0,0"], "repeated"),
        (["--variants", "single_expert"], "--taus needs geminus"),
        (["--routes-per-type", "0"], "--routes-per-type must be >= 1"),
        (["--first-index", "3"], "overlaps the recorded routes"),
        (
            ["--train-routes-per-type", "1"],
            "--val-routes-per-type 1 must be >= 1 and below --train-routes-per-type 1",
        ),
        (["--val-routes-per-type", "0"], "--val-routes-per-type 0 must be >= 1"),
    ):
        with pytest.raises(SystemExit) as exc:
            cli.parse_args(argv)
        assert exc.value.code == 2
        assert message in capsys.readouterr().err


def test_defaults_and_their_estimate():
    args = cli.parse_args([])
    assert args.seed_list == [0, 1, 2, 3, 4] and args.variant_list == list(cli.PAPER_VARIANTS)
    assert args.routes_per_type == 10 and args.tau_list == [0.0, 1.01] and args.tau_seed_list == [0]
    assert cli.parse_args(["--tau-seeds", "0"]).tau_seed_list == [0, 1, 2, 3, 4]
    assert args.drive_batch == 10
    estimate = plan.estimate_minutes(args)
    assert sum(estimate.values()) < 60  # the worst case: every variant chooses 10 epochs (docs/study.md)
    fixed = plan.estimate_minutes(cli.parse_args(["--epochs", "5"]))
    assert 1.4 < sum(estimate.values()) / sum(fixed.values()) < 1.7  # the budget stage's cost at most
    overrides = training.fit_overrides(args, args_dir := __import__("pathlib").Path("/d"), 5)
    assert "data.num_workers=0" in overrides and f"data.dataset.root={args_dir}" in overrides
    # the recipe: the last of 5 epochs at a tenth of the rate, validated once at the end
    assert {"trainer.max_epochs=5", "optimizer.lr_milestones=[4]", "optimizer.lr_gamma=0.1"} <= set(overrides)
    assert "++trainer.check_val_every_n_epoch=5" in overrides
    assert "runtime.channels_last=true" in overrides  # training.RUNTIME, the closed loop's layout too


def test_a_run_is_reused_only_with_the_same_fit_overrides():
    wanted = [
        "data=embedded",
        "data.dataset.max_samples=200",
        "trainer.deterministic=true",
        "data.num_workers=0",
    ]
    recorded = {
        "experiment": "geminus", "seed": "1", "data": "embedded", "data.dataset.max_samples": "200",
        "trainer.deterministic": "True", "data.num_workers": "0", "launcher": "joblib", "trainer.max_epochs": "5",
    }  # fmt: skip
    assert training._same_overrides(recorded, wanted)
    assert not training._same_overrides({**recorded, "model/image_encoder": "test_resnet"}, wanted)
    assert not training._same_overrides({**recorded, "data.dataset.max_samples": "300"}, wanted)


def test_plan_prints_the_power_and_the_estimate_and_trains_nothing(tmp_path, capsys):
    from moedrive.study import power, stats

    assert cli.main(["--plan", "--out", str(tmp_path / "never")]) == 0
    out = capsys.readouterr().out
    routes = 10 * plan.N_TYPES  # the default 10 held-out routes of every scenario type
    expected = power.power_analysis(stats.DEFAULT_COMPONENTS, 5, routes, plan.N_TYPES)
    assert f"is {expected['detectable_difference']:.1f} DS" in out and "defaults" in out
    assert "estimate on an idle machine" in out and not (tmp_path / "never").exists()
    # a previous study's components: a larger seed variance needs more seeds
    comps = {"model": 40.0, "route": 500.0, "route_x_variant": 20.0, "residual": 200.0}
    (tmp_path / "report.json").write_text(json.dumps({"components": {"driving_score": comps}}))
    planned = plan.plan(cli.parse_args(["--plan", "--plan-from", str(tmp_path)]))
    assert planned["components"] == comps and planned["source"].endswith("report.json")
    assert planned["power"]["detectable_difference"] > expected["detectable_difference"]
    assert planned["power"] == power.power_analysis(comps, 5, routes, plan.N_TYPES)


def test_plan_from_a_folder_without_components_ends_in_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["--plan", "--plan-from", str(tmp_path)])
    assert exc.value.code == 2 and "cannot read" in capsys.readouterr().err
    (tmp_path / "report.json").write_text(json.dumps({"variants": {}}))
    with pytest.raises(SystemExit) as exc:
        cli.main(["--plan", "--plan-from", str(tmp_path)])
    assert exc.value.code == 2 and "has no components.driving_score" in capsys.readouterr().err


def test_a_collapsed_gate_exits_3_unless_accepted():
    balance = {
        "vanilla_moe": {"max_share": {"0": 0.42, "1": 0.996}, "collapsed_seeds": [1]},
        "geminus": {"max_share": {"0": 0.31, "1": 0.35}, "collapsed_seeds": []},
    }
    lines, rc = cli.collapse_verdict({"routing_balance": balance})
    assert rc == 3 and len(lines) == 2
    assert lines[0].startswith("moedrive study: error: vanilla_moe seed 1: one expert drove 99.6%")
    assert "exit 3" in lines[1] and "--allow-collapse" in lines[1]
    lines, rc = cli.collapse_verdict({"routing_balance": balance}, allow=True)
    assert rc == 0 and len(lines) == 1 and lines[0].startswith("moedrive study: warning: vanilla_moe seed 1")
    balance["vanilla_moe"]["collapsed_seeds"] = []
    assert cli.collapse_verdict({"routing_balance": balance}) == ([], 0)
    assert cli.parse_args(["--allow-collapse"]).allow_collapse and not cli.parse_args([]).allow_collapse

"""The study's budget stage (moedrive.study.budget): the rule, the summary of calibration drives, which fits it
trains and keeps, and the options (no training, no driving; the end-to-end study drives a real selection)."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest

from moedrive.evaluation.score import make_route_record
from moedrive.sim.scenarios import SCENARIO_TYPES, suite
from moedrive.study import budget, cli, markdown

ROUTES = suite(2, first_index=budget.CALIBRATION_FIRST_INDEX, types=SCENARIO_TYPES[:4])


def _records(completion) -> list[dict]:
    return [
        make_route_record(
            route_id=f"RouteScenario_{r.route_id}_rep0",
            scenario_name=r.sim_type,
            route_completion_pct=float(c),
            infractions={},
            index=i,
        )
        for i, (r, c) in enumerate(zip(ROUTES, completion))
    ]


def test_the_rule_takes_the_best_and_the_fewer_epochs_on_a_tie():
    assert budget.choose({5: 70.0, 10: 80.0}) == 10
    assert budget.choose({5: 80.0, 10: 70.0}) == 5
    assert budget.choose({10: 75.0, 5: 75.0, 15: 74.0}) == 5
    with pytest.raises(ValueError, match="no candidate"):
        budget.choose({})


def test_summary_of_the_calibration_drives():
    n = len(ROUTES)
    low, high = np.full(n, 50.0), np.full(n, 50.0)
    high[:4] = 100.0  # four routes completed: successes at 10 epochs
    records = {
        budget.candidate_label("geminus", 0, 5): _records(low),
        budget.candidate_label("geminus", 0, 10): _records(high),
        budget.candidate_label("single_expert", 0, 5): _records(high),
        budget.candidate_label("single_expert", 0, 10): _records(low),
    }
    out = budget.summarize(records, ROUTES, ["single_expert", "geminus"], [0], [5, 10])
    g, s = out["geminus"], out["single_expert"]
    assert g["chosen_epochs"] == 10 and s["chosen_epochs"] == 5
    assert g["calibration"]["5"] == {"driving_score": 50.0, "success_rate": 0.0}
    assert g["calibration"]["10"]["driving_score"] == pytest.approx((4 * 100 + (n - 4) * 50) / n)
    assert g["calibration"]["10"]["success_rate"] == pytest.approx(100 * 4 / n)
    gain = g["gain_over_fewest"]  # paired by route: +50 on four routes of eight
    assert gain["mean"] == pytest.approx(200 / n) and gain["lo"] < gain["mean"] < gain["hi"]
    assert "paired by route" in gain["method"] and "conditional on these fits" in gain["method"]
    assert "gain_over_fewest" not in s  # the fewest epochs chosen: nothing to compare


def _args(**kw) -> argparse.Namespace:
    base = dict(variant_list=["single_expert", "geminus"], seed_list=[0, 1, 2], budget_epoch_list=[5, 10],
                budget_seed_list=[0], max_samples=3000)  # fmt: skip
    return argparse.Namespace(**{**base, **kw})


def test_every_seed_trains_at_its_variants_budget_and_the_budget_fits_are_kept(tmp_path):
    calls = []

    def fake_train(args, data_dir, runs_dir, variants, seeds, epochs):
        calls.append((runs_dir.name, tuple(variants), tuple(seeds), epochs))
        return {(v, s): runs_dir / f"{v},{s}" for v in variants for s in seeds}

    done = {("single_expert", 0): tmp_path / "runs/e5/kept", ("geminus", 0): tmp_path / "runs/e10/kept"}
    runs = budget.train_at_budget(
        _args(), tmp_path, tmp_path, {"single_expert": 5, "geminus": 10}, done, fake_train
    )
    assert calls == [("e5", ("single_expert",), (1, 2), 5), ("e10", ("geminus",), (1, 2), 10)]
    assert (
        runs[("geminus", 0)] == done[("geminus", 0)]
        and runs[("geminus", 2)] == tmp_path / "runs/e10/geminus,2"
    )
    assert list(runs) == [(v, s) for v in ("single_expert", "geminus") for s in (0, 1, 2)]


def test_one_candidate_is_a_fixed_budget_that_trains_and_drives_nothing(tmp_path):
    def no_train(*_a, **_k):
        raise AssertionError("a fixed budget trains nothing in the budget stage")

    chosen, runs, record = budget.select_budget(_args(budget_epoch_list=[7]), tmp_path, tmp_path, no_train)
    assert chosen == {"single_expert": 7, "geminus": 7} and runs == {}
    assert record["method"] == "fixed" and record["candidates"] == [7]
    text = "\n".join(markdown.budget_text(record))
    assert "7 epochs for every variant" in text and "tuned on SingleExpert" in text


def test_the_report_section_and_header():
    record = {
        "candidates": [5, 10], "max_samples": 3000, "sample_cap": "same", "method": "selected on calibration routes",
        "rule": budget.RULE, "seeds": [0], "routes": 33, "routes_per_type": 3, "first_index": 3000,
        "variants": {
            "single_expert": {"chosen_epochs": 5, "calibration": {"5": {"driving_score": 81.25, "success_rate": 60.0},
                                                                   "10": {"driving_score": 79.0, "success_rate": 55.0}}},
            "geminus": {"chosen_epochs": 10, "calibration": {"5": {"driving_score": 70.0, "success_rate": 40.0},
                                                              "10": {"driving_score": 78.0, "success_rate": 52.0}},
                        "gain_over_fewest": {"mean": 8.0, "lo": 2.5, "hi": 13.5}},
        },
    }  # fmt: skip
    text = "\n".join(markdown.budget_text(record))
    assert "| single_expert | 81.2 / 60 | 79.0 / 55 | 5 | - |" in text
    assert "| geminus | 70.0 / 40 | 78.0 / 52 | 10 | +8.0 [2.5, 13.5] |" in text
    assert "one seed, so conditional on those fits" in text and "33 calibration routes" in text
    assert markdown.epochs_text({"single_expert": 5, "geminus": 10}) == "epochs single_expert 5, geminus 10"
    assert markdown.epochs_text({"a": 5, "b": 5}) == markdown.epochs_text(5) == "5 epochs"


def test_budget_options(capsys):
    args = cli.parse_args([])
    assert (
        args.budget_epoch_list == [5, 10]
        and args.budget_seed_list == [0]
        and args.budget_routes_per_type == 3
    )
    assert cli.parse_args(["--epochs", "3"]).budget_epoch_list == [3]
    assert cli.parse_args(["--budget-epochs", "10,5", "--budget-seeds", "1,2"]).budget_epoch_list == [5, 10]
    for argv, message in (
        (["--epochs", "3", "--budget-epochs", "5,10"], "exclude each other"),
        (["--budget-seeds", "7"], "--budget-seeds '7': one or more of --seeds"),
        (["--budget-epochs", "0,5"], "positive integers"),
        (["--first-index", "2995", "--routes-per-type", "10"], "overlap the budget's calibration routes"),
    ):
        with pytest.raises(SystemExit) as exc:
            cli.parse_args(argv)
        assert exc.value.code == 2 and message in capsys.readouterr().err
    # a fixed budget may use the calibration indices for held-out routes (no calibration drives)
    assert cli.parse_args(["--epochs", "5", "--first-index", "3000"]).first_index == 3000
    assert budget.runs_dir_for(Path("/o"), 10) == Path("/o/runs/e10")

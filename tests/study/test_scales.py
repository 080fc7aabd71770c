"""``moedrive study --scales``: the per-scale settings, the cost printed first, the summary of the scales' reports
(no training: the study of each scale is replaced by one that writes a report with known contrasts)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from moedrive.study import cli, plan, scales


def _fake_report(folder: Path, scale: int, seeds: list[int]) -> None:
    gap = -6.0 + 2.0 * scale  # a gap that closes with the data
    contrast = {"mean": gap, "lo": gap - 3.0, "hi": gap + 3.0, "df": 4.0, "p": 0.01, "p_holm": 0.02}
    report = {
        "settings": {"train_clips": 50 * scale, "seeds": seeds},
        "variants": {
            v: {"driving_score": {"mean": 80.0 + d, "lo": 75.0 + d, "hi": 85.0 + d}}
            for v, d in (("single_expert", 0.0), ("geminus", gap))
        },
        "contrasts": {
            "geminus-single_expert": {**contrast, "significant": True, "method": "t"},
            "scenario_routed": {
                **contrast,
                "mean": gap / 2,
                "lo": gap / 2 - 2.0,
                "hi": gap / 2 + 2.0,
                "significant": False,
                "method": "t",
            },
        },
    }
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "report.json").write_text(json.dumps(report))


def test_each_scale_multiplies_the_clips_and_the_sample_cap_and_keeps_the_rest():
    args = cli.parse_args(["--scales", "1,3,9", "--scale-seeds", "9:0,1", "--out", "/o"])
    assert args.scale_list == [1, 3, 9] and args.scale_seed_map == {9: [0, 1]}
    subs = [scales.scale_args(args, s, first=s == 1) for s in args.scale_list]
    # 6 recorded clips per type of which 1 validates: 5 / 15 / 45 training clips, the validation clip kept
    assert [s.train_routes_per_type for s in subs] == [6, 16, 46]
    assert all(s.val_routes_per_type == 1 for s in subs)
    assert [s.max_samples for s in subs] == [3000, 9000, 27000]
    assert [s.seed_list for s in subs] == [[0, 1, 2, 3, 4], [0, 1, 2, 3, 4], [0, 1]]
    # scale 1 is the study itself (its folder and every stage); the others drop the taus and forced rows
    assert [s.out for s in subs] == ["/o", "/o/scale-3x", "/o/scale-9x"]
    assert [s.no_references for s in subs] == [False, True, True]
    assert subs[0].tau_list == [0.0, 1.01] and subs[0].forced_seed_list == [0]
    assert vars(subs[0]) == {**vars(args), "scales": None}
    assert all(
        s.tau_list == [] and s.forced_seed_list == [] and s.budget_epoch_list == [5, 10] for s in subs[1:]
    )
    assert all(s.first_index == args.first_index and s.routes_per_type == 10 for s in subs)
    # the cost: a 3x scale trains three times the samples of the 1x one with the same fits
    rows = scales.scale_plan(args)
    t1, t3 = rows[0]["estimate_min"]["train"], rows[1]["estimate_min"]["train"]
    assert 2.5 < t3 / t1 < 3.0 and rows[2]["fits"] == 8 and rows[0]["fits"] == 20
    assert rows[0]["estimate_min"]["closed loop"] > rows[1]["estimate_min"]["closed loop"]  # references at 1x


def test_bad_scale_options_end_in_one_line(capsys):
    for argv, message in (
        (["--scales", "3,1"], "increasing"),
        (["--scales", "0,1"], "integers >= 1"),
        (["--scales", "a"], "comma-separated integers"),
        (["--scales", "1,3", "--scale-seeds", "9:0"], "scale 9 is not among --scales"),
        (["--scales", "1,3", "--scale-seeds", "3"], "expected SCALE:SEEDS"),
        (["--scale-seeds", "3:0"], "--scale-seeds needs --scales"),
    ):
        with pytest.raises(SystemExit) as exc:
            cli.parse_args(argv)
        assert exc.value.code == 2
        err = capsys.readouterr().err
        last = err.strip().splitlines()[-1]
        assert last.startswith("moedrive study: error: ") and message in last
    # a scale whose recording would reach the held-out routes
    args = cli.parse_args(["--scales", "1,400"])
    with pytest.raises(SystemExit):
        scales.scale_args(args, 400, first=False)
    assert "overlaps the held-out routes" in capsys.readouterr().err


def test_plan_prints_the_cost_of_every_scale_and_runs_nothing(capsys):
    called = []
    args = cli.parse_args(["--scales", "1,2", "--plan"])
    assert scales.run_scales(args, lambda sub: called.append(sub) or 0) == 0
    out = capsys.readouterr().out
    assert not called
    assert "2 scales" in out and "1x: 5 training clips per type, up to 3000 samples" in out
    assert "2x: 10 training clips per type, up to 6000 samples" in out


def test_the_summary_follows_both_contrasts_per_scale(tmp_path, capsys):
    seen = []

    def fake_study(sub):
        seen.append((sub.out, sub.train_routes_per_type, sub.max_samples, sub.seed_list))
        scale = 1 if sub.out == str(tmp_path) else int(Path(sub.out).name.split("-")[1][:-1])
        _fake_report(Path(sub.out), scale, sub.seed_list)
        return 0

    args = cli.parse_args(["--scales", "1,3", "--scale-seeds", "3:0,1", "--out", str(tmp_path)])
    assert scales.run_scales(args, fake_study) == 0
    assert seen == [
        (str(tmp_path), 6, 3000, [0, 1, 2, 3, 4]),
        (str(tmp_path / "scale-3x"), 16, 9000, [0, 1]),
    ]
    summary = json.loads((tmp_path / "scales.json").read_text())
    rows = summary["scales"]
    assert [r["scale"] for r in rows] == [1, 3] and [r["seeds"] for r in rows] == [[0, 1, 2, 3, 4], [0, 1]]
    assert [r["contrasts"]["geminus-single_expert"]["mean"] for r in rows] == [-4.0, 0.0]
    assert [r["contrasts"]["scenario_routed"]["mean"] for r in rows] == [-2.0, 0.0]
    assert rows[1]["variants"]["geminus"] == {"mean": 80.0, "lo": 75.0, "hi": 85.0}
    assert all(r["minutes"] >= 0.0 for r in rows) and summary["minutes"] >= 0.0
    md = (tmp_path / "scales.md").read_text()
    assert "| 1x | 5 | 3000 | 0,1,2,3,4 | 80.0 [75.0, 85.0] | 76.0 [71.0, 81.0]" in md
    assert (
        "-4.0 [-7.0, -1.0], p_holm 0.02 | -2.0 [-4.0, 0.0], p_holm 0.02" in md
        and "| 3x | 15 | 9000 | 0,1 |" in md
    )
    assert (tmp_path / "gap_vs_scale.png").stat().st_size > 1000
    assert "scales report" in capsys.readouterr().out


def test_a_failing_scale_stops_the_scales_with_its_status(tmp_path, capsys):
    calls = []

    def fake_study(sub):
        calls.append(sub.out)
        return 3

    args = cli.parse_args(["--scales", "1,3", "--out", str(tmp_path)])
    assert scales.run_scales(args, fake_study) == 3
    assert len(calls) == 1 and not (tmp_path / "scales.json").exists()
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["moedrive study: error: scale 1x ended with exit 3; the scales after it did not run"]


def test_the_estimate_counts_every_scenario_type():
    args = cli.parse_args(["--epochs", "5"])  # a fixed budget: no calibration drives beside the held-out ones
    one = plan.estimate_minutes(args)["closed loop"]
    args.routes_per_type *= 2
    assert plan.estimate_minutes(args)["closed loop"] == pytest.approx(2 * one)
    from moedrive.sim.scenarios import SCENARIO_TYPES

    assert len(SCENARIO_TYPES) == plan.N_TYPES  # the suite the study drives

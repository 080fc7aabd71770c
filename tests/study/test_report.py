"""report.json from hand-made closed-loop records: the keys, the numbers, the scorer cross-check."""

from __future__ import annotations

import json

import numpy as np
import pytest

from moedrive.evaluation.score import make_route_record
from moedrive.sim.scenarios import SCENARIO_TYPES, suite
from moedrive.study import report as study_report
from moedrive.study.stats import model_label
from moedrive.subsets import SUBSETS

ROUTES = suite(2, first_index=2000, types=SCENARIO_TYPES[:10])  # 20 routes, 2 per type of the first ten
SEEDS = [0, 1, 2]
VARIANTS = ["single_expert", "geminus"]


def _records(completion: np.ndarray) -> list[dict]:
    """Leaderboard records: a route completed 100% without infraction is a success; otherwise its DS = completion."""
    out = []
    for i, (spec, c) in enumerate(zip(ROUTES, completion)):
        record = make_route_record(
            route_id=f"RouteScenario_{spec.route_id}_rep0",
            scenario_name=spec.sim_type,
            route_completion_pct=float(c),
            infractions={},
            index=i,
            meta={"expert_log": ["global"] * 3 + ["merging"]},
        )
        out.append(record)
    return out


def _report(shift: float = 20.0) -> dict:
    rng = np.random.default_rng(0)
    records = {}
    difficulty = rng.choice([40.0, 100.0], size=len(ROUTES))  # a route property, shared by every model
    for seed in SEEDS:
        base = difficulty.copy()
        base[rng.choice(len(ROUTES), size=2, replace=False)] = (
            70.0  # each trained model differs on two routes
        )
        records[model_label("single_expert", seed)] = _records(base)
        better = np.minimum(base + shift, 100.0)
        records[model_label("geminus", seed)] = _records(better)
        records[model_label("geminus", seed, 0.0)] = _records(base)
    records["expert"] = _records(np.full(len(ROUTES), 100.0))
    metrics = {"l2_avg": 1.0, "l2": {"0.5": 0.5, "1.0": 0.8, "1.5": 1.2, "2.0": 1.5}, "router_accuracy": None}
    open_loop = {model_label(v, s): {**metrics, "l2_avg": 1.0 + s} for v in VARIANTS for s in SEEDS}
    return study_report.build_report(
        records=records,
        routes=ROUTES,
        runs={},
        open_loop=open_loop,
        variants=VARIANTS,
        seeds=SEEDS,
        taus=[0.0],
        taus_default={s: 0.5 for s in SEEDS},
        uncertainty=None,
        settings={
            "seeds": SEEDS,
            "variants": VARIANTS,
            "machine": "test",
            "epochs": 1,
            "max_samples": 10,
            "train_clips": 1,
            "val_clips": 1,
            "routes": len(ROUTES),
            "routes_per_type": 2,
            "first_index": 2000,
        },  # fmt: skip
    )


def test_report_json_keys_and_numbers(tmp_path):
    report = _report()
    assert set(report) >= {"variants", "pairs", "tau_curve", "settings", "open_loop", "paper", "ordering"}
    for v in VARIANTS:
        row = report["variants"][v]
        assert row["seeds"] == 3 and row["routes"] == len(ROUTES)
        for key in ("driving_score", "success_rate", "multi_ability_mean"):
            entry = row[key]
            assert set(entry) >= {"mean", "lo", "hi", "df", "method", "components"}
            assert entry["lo"] < entry["hi"] and entry["df"] > 1 and "Satterthwaite" in entry["method"]
            assert set(entry["components"]) == {"model", "route", "route_x_variant", "residual"}
        assert set(row["abilities"]) == set(SUBSETS)
        for ability in SUBSETS:
            interval = row["abilities"][ability]
            assert interval["hi"] > interval["lo"]  # never zero width, also at 0% or 100%
    single = report["variants"]["single_expert"]["driving_score"]["mean"]
    geminus = report["variants"]["geminus"]["driving_score"]["mean"]
    assert geminus > single
    pair = report["pairs"]["geminus-single_expert"]
    assert set(pair) >= {
        "ds_diff",
        "p_value",
        "sr_diff",
        "significant",
        "mean",
        "lo",
        "hi",
        "df",
        "p",
        "p_holm",
    }
    assert pair["mean"] == pair["ds_diff"]["mean"] == pytest.approx(geminus - single)
    assert pair["lo"] > 0 and pair["p"] < 0.05 and pair["p_holm"] < 0.05 and pair["significant"]
    assert "Satterthwaite" in pair["method"] and pair["success_rate"]["p_holm"] >= pair["success_rate"]["p"]
    # two variants: one pair, Holm changes nothing; the headline contrast is that pair
    assert pair["p_holm"] == pytest.approx(pair["p"])
    assert set(report["contrasts"]) == {"geminus-single_expert"}
    assert report["contrasts"]["geminus-single_expert"]["mean"] == pytest.approx(pair["mean"])
    assert report["power"]["detectable_difference"] > 0 and report["power"]["seeds"] == 3
    assert set(report["abilities"]["merging"]["pairs"]) == {"geminus-single_expert"}
    # the trained tau (0.5) is the geminus row; tau 0 is the base policy again
    assert [p["tau"] for p in report["tau_curve"]] == [0.0, 0.5]
    assert report["tau_curve"][0]["driving_score"]["mean"] == pytest.approx(single)
    assert report["tau_curve"][1]["driving_score"]["mean"] == pytest.approx(geminus)
    # tau 0 against the trained tau on the same seeds and routes: exactly minus the GEMINUS - SingleExpert shift
    vs_trained = report["tau_curve"][0]["driving_score_vs_trained"]
    assert vs_trained["mean"] == pytest.approx(single - geminus) and vs_trained["hi"] < 0
    assert (
        "paired on the same models" in vs_trained["method"]
        and "driving_score_vs_trained" not in report["tau_curve"][1]
    )
    assert report["open_loop"]["geminus"]["l2_avg"]["mean"] == pytest.approx(2.0)
    expert = report["references"]["expert"]["driving_score"]
    assert expert["mean"] == pytest.approx(100.0) and expert["hi"] == 100.0
    assert (
        "Wilson" in expert["method"] and 80.0 < expert["lo"] < 86.0
    )  # 20 routes, no variance: never [100, 100]
    assert report["ordering"]["claims"][0]["verdict"] == "reproduced (significant after Holm)"
    path = study_report.write(tmp_path, report)
    text = path.read_text()
    assert "| GEMINUS (1+2+3) - SingleExpert-E2E |" not in text  # the pair row uses the short titles
    assert "GEMINUS - SingleExpert-E2E" in text and "**yes**" in text
    assert "The pre-registered questions" in text and "p Holm" in text and "## Power" in text
    assert "one seed" not in text.split("## GEMINUS against tau")[1].split("\n\n")[1]  # 3 tau seeds
    assert json.loads((tmp_path / "report.json").read_text())["pairs"]["geminus-single_expert"]["significant"]
    assert (tmp_path / "ds_per_variant.png").exists() and (tmp_path / "ds_vs_tau.png").exists()


def test_routes_must_match_between_models():
    records = {model_label("single_expert", 0): _records(np.full(len(ROUTES), 50.0))}
    records[model_label("single_expert", 1)] = list(reversed(records[model_label("single_expert", 0)]))
    with pytest.raises(study_report.StudyError, match="other routes"):
        study_report.model_matrices(records, [model_label("single_expert", s) for s in (0, 1)])


def test_report_md_rows_are_pinned_to_the_digit():
    """Table III and the open-loop table of the fixed records above, as the study printed them before its
    tables moved to moedrive.evaluation.tables (shared with the demo)."""
    from moedrive.study.markdown import markdown

    report = _report()
    report["settings"]["timings_s"] = {"train": 1.5}
    md = markdown(report).splitlines()
    head = md.index(
        "| Method | Seeds | Routes | Driving Score | Success Rate (%) | MultiAbility Mean (%) | Merging | "
        "Overtaking | Emergency Brake | Give Way | Traffic Sign |"
    )
    assert md[head + 1] == "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"
    assert md[head + 2 : head + 5] == [
        "| Rule-based expert (privileged) | 1 | 20 | 100.0 [83.9, 100.0] | 100.0 [83.9, 100.0] | 100.0 [83.9, 100.0] "
        "| 100 [51, 100] | 100 [51, 100] | 100 [51, 100] | 100 [51, 100] | 100 [51, 100] |",
        "| SingleExpert-E2E | 3 | 20 | 81.0 [72.7, 89.3] | 63.3 [44.9, 81.8] | 63.3 [44.9, 81.8] | 58 [0, 100] "
        "| 0 [0, 49] | 67 [0, 100] | 100 [51, 100] | 92 [64, 100] |",
        "| GEMINUS (1+2+3) | 3 | 20 | 88.3 [80.0, 96.7] | 63.3 [44.9, 81.8] | 63.3 [44.9, 81.8] | 58 [0, 100] "
        "| 0 [0, 49] | 67 [0, 100] | 100 [51, 100] | 92 [64, 100] |",
    ]
    head = md.index(
        "| Method | Avg. L2 (m) | L2 0.5 s | L2 1.0 s | L2 1.5 s | L2 2.0 s | Router accuracy (%) |"
    )
    assert md[head + 1 : head + 4] == [
        "|---|---:|---:|---:|---:|---:|---:|",
        "| SingleExpert-E2E | 2.000 ± 1.000 | 0.500 ± 0.000 | 0.800 ± 0.000 | 1.200 ± 0.000 | 1.500 ± 0.000 | - |",
        "| GEMINUS (1+2+3) | 2.000 ± 1.000 | 0.500 ± 0.000 | 0.800 ± 0.000 | 1.200 ± 0.000 | 1.500 ± 0.000 | - |",
    ]
    assert "| train | 1.5 |" in md


def test_success_per_scenario_type_and_a_collapsed_gate():
    from moedrive.study.markdown import routing_balance_lines, scenario_type_table

    types = sorted({spec.sim_type for spec in ROUTES})
    first = ROUTES[0].sim_type

    def recs(succeeding: set[str], log: list[str]) -> list[dict]:
        out = _records(np.array([100.0 if s.sim_type in succeeding else 50.0 for s in ROUTES]))
        for record in out:
            record["meta"]["expert_log"] = log
        return out

    records = {
        model_label("single_expert", 0): recs(set(types), ["global"]),
        model_label("single_expert", 1): recs(set(types), ["global"]),
        model_label("geminus", 0): recs({first}, ["merging"] * 99 + ["global"]),  # 99% to one expert
        model_label("geminus", 1): recs(set(), ["merging"] * 5 + ["global"] * 5),
    }
    variants, seeds = ["single_expert", "geminus"], [0, 1]
    rows = study_report.scenario_type_rows(records, variants, seeds)
    assert set(rows["geminus"]) == set(types) and len(types) == 10
    row = rows["geminus"][first]  # 2 routes a seed: both succeed on seed 0, none on seed 1
    assert row["routes"] == 2 and row["success_rate_per_seed"] == [100.0, 0.0] and row["success_rate"] == 50.0
    assert row["driving_score"] == pytest.approx(75.0)  # DS 100, 100 (seed 0) and 50, 50 (seed 1)
    assert row["experts"] == pytest.approx({"global": 12 / 220, "merging": 208 / 220})  # 2x100 + 2x10 frames
    assert rows["geminus"][types[1]]["success_rate"] == 0.0
    assert all(
        r["success_rate"] == 100.0 and r["experts"] == {"global": 1.0} for r in rows["single_expert"].values()
    )

    balance = study_report.routing_balance(records, variants, seeds)
    assert set(balance) == {"geminus"}  # one expert: nothing to balance
    assert balance["geminus"]["max_share"] == {"0": 0.99, "1": 0.5}
    assert balance["geminus"]["collapsed_seeds"] == [0]  # above study_report.COLLAPSE_SHARE = 0.9

    report = {"scenario_types": rows, "routing_balance": balance}
    table = scenario_type_table(report).splitlines()
    assert table[0] == "| Scenario type | SingleExpert-E2E | GEMINUS |"
    assert f"| {first} | 100 (100/100) | 50 (100/0) |" in table and len(table) == 2 + 10
    lines = routing_balance_lines(report)
    assert lines[0] == "- GEMINUS: the busiest expert's share of the frames seed 0: 99.0%, seed 1: 50.0%"
    assert lines[1].startswith("  **Collapsed gate** (one expert above 90% of the frames) on seed(s) 0:")

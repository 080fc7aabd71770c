"""One tiny ``moedrive study``: 2 variants x 2 seeds, a budget of 1 or 2 epochs chosen on seed 0's calibration
drives, 1 route per type, 1 extra tau, the forced rows of one seed.

Asserts the report's structure and that its numbers are the runs' numbers (the closed-loop results files, the run
folders' metrics.json), then re-runs it to check that every piece is reused.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from moedrive.evaluation.b2d_score import score_results
from moedrive.subsets import EMBEDDED_SCENARIO_TYPE_SUBSETS, SUBSETS

pytestmark = pytest.mark.slow(rank=0)  # the longest module: the first a worker of `make test` starts

ARGS = [
    "--seeds", "0,1", "--variants", "single_expert,geminus", "--budget-epochs", "1,2", "--budget-routes-per-type", "1",
    "--max-samples", "200",
    "--train-routes-per-type", "2", "--val-routes-per-type", "1", "--routes-per-type", "1", "--taus", "0.0", "--tau-seeds", "0",
    "--workers", "2", "--resamples", "199", "--no-references", "--bins", "5", "--forced-seeds", "1",
    "--subset-controls", "merging",
    "--allow-collapse",  # a 1-epoch GEMINUS's router is near-uniform: the Global Expert drives nearly every frame
]  # fmt: skip
N_TYPES = len(EMBEDDED_SCENARIO_TYPE_SUBSETS)  # one held-out route per type


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    from moedrive.study.cli import main

    out = tmp_path_factory.mktemp("study")
    assert main(["--out", str(out), *ARGS]) == 0
    return out


def test_report_structure_and_numbers_from_the_runs(study):
    report = json.loads((study / "report.json").read_text())
    assert set(report) >= {"variants", "pairs", "tau_curve", "settings"}
    assert set(report["variants"]) == {"single_expert", "geminus"}
    for variant, row in report["variants"].items():
        assert row["seeds"] == 2 and row["routes"] == N_TYPES
        for key in ("driving_score", "success_rate"):
            assert set(row[key]) >= {"mean", "lo", "hi", "df", "method", "components"}
            assert row[key]["lo"] <= row[key]["mean"] <= row[key]["hi"] and row[key]["lo"] < row[key]["hi"]
        assert set(row["abilities"]) == set(SUBSETS)
        # the numbers are the closed-loop results files' numbers (mean over the seeds of the scorer's DS)
        per_seed = []
        for seed in (0, 1):
            folder = study / "closed_loop" / f"{variant},seed={seed}"
            records = [
                r
                for f in sorted(folder.glob("*.json"))
                for r in json.loads(f.read_text())["_checkpoint"]["records"]
            ]
            assert len(records) == N_TYPES
            per_seed.append(
                score_results({"_checkpoint": {"records": records}}, N_TYPES, abilities="embedded")
            )
        ds = sum(s["driving_score"] for s in per_seed) / 2
        assert math.isclose(row["driving_score"]["mean"], ds, abs_tol=1e-6)
        assert math.isclose(
            row["success_rate"]["mean"], sum(s["success_rate"] for s in per_seed) / 2, abs_tol=1e-6
        )
        # per scenario type: each type's one route per seed, its success the records' own
        types = report["scenario_types"][variant]
        assert len(types) == N_TYPES and all(t["routes"] == 1 for t in types.values())
        for seed in (0, 1):
            folder = study / "closed_loop" / f"{variant},seed={seed}"
            for f in sorted(folder.glob("*.json")):
                (record,) = json.loads(f.read_text())["_checkpoint"]["records"]
                won = record["status"] in ("Completed", "Perfect") and not any(
                    v for k, v in record["infractions"].items() if k != "min_speed_infractions"
                )
                assert types[record["scenario_name"]]["success_rate_per_seed"][seed] == (
                    100.0 if won else 0.0
                )
    balance = report["routing_balance"]
    assert set(balance) == {"geminus"} and set(balance["geminus"]["max_share"]) == {"0", "1"}
    assert all(0.0 < share <= 1.0 for share in balance["geminus"]["max_share"].values())
    pair = report["pairs"]["geminus-single_expert"]
    assert set(pair["ds_diff"]) == {"mean", "lo", "hi"} and 0.0 <= pair["p_value"] <= 1.0
    assert set(pair) >= {"mean", "lo", "hi", "df", "p", "p_holm", "significant", "method"}
    assert pair["p_holm"] == pytest.approx(pair["p"]) and pair["significant"] == (pair["p_holm"] < 0.05)
    assert report["contrasts"]["geminus-single_expert"]["mean"] == pytest.approx(pair["mean"])
    assert set(report["components"]["driving_score"]) == {"model", "route", "route_x_variant", "residual"}
    assert report["power"]["seeds"] == 2 and report["power"]["routes"] == N_TYPES
    assert not report["design"]["stratified"]  # one route per type: the route term holds the type effects
    diff = (
        report["variants"]["geminus"]["driving_score"]["mean"]
        - report["variants"]["single_expert"]["driving_score"]["mean"]
    )
    assert math.isclose(pair["ds_diff"]["mean"], diff, abs_tol=1e-6)
    assert [p["tau"] for p in report["tau_curve"]] == [0.0, 0.5]
    assert report["tau_curve"][1]["driving_score"]["mean"] == pytest.approx(
        report["variants"]["geminus"]["driving_score"]["mean"]
    )
    # open loop: the run folders' metrics.json, averaged over seeds
    runs = {k: json.loads((Path(v) / "metrics.json").read_text()) for k, v in report["runs"].items()}
    l2 = [runs[f"geminus,seed={s}"]["l2_avg"] for s in (0, 1)]
    assert report["open_loop"]["geminus"]["l2_avg"]["mean"] == pytest.approx(sum(l2) / 2)
    u = report["uncertainty"]
    assert u["checkpoints"] == 2 and sum(b["frames"] for b in u["bins"]) == u["frames"] > 0
    per = u["spearman_u_vs_gap"]["per_checkpoint"]
    assert len(per) == 2 and sum(c["frames"] for c in per) == u["frames"]
    assert all("p_value" not in c for c in per)  # no pooled iid p-value
    matrix = u["l2_per_subset"]  # every expert on every subset's frames: each frame's label is one subset
    assert sum(matrix["frames"].values()) == u["frames"] and set(matrix["subsets"]) == set(SUBSETS)
    assert all(v is None or v > 0 for row in matrix["mean"].values() for v in row.values())
    trained = u["training_samples"]
    assert (
        0 < trained["total"] <= 200 and sum(trained["per_subset"].values()) == trained["total"]
    )  # --max-samples
    vs_trained = report["tau_curve"][0]["driving_score_vs_trained"]  # tau 0 against the trained 0.5, paired
    assert vs_trained["lo"] < vs_trained["hi"] and 0.0 <= vs_trained["p_holm"] <= 1.0
    assert report["settings"]["seeds"] == [0, 1] and report["settings"]["routes"] == N_TYPES
    # the forced rows: GEMINUS seed 1 again with each route's scene expert, then with the Global Expert: that
    # one is seed 1's tau-0 drive (--tau-seeds 0: every seed; U(x) >= 0 sends every frame there), not a second
    assert not (study / "closed_loop" / "geminus,seed=1,forced=global").exists()
    for forced, expected in (("scene", None), ("global", {"global": 1.0})):
        folder = (
            study / "closed_loop" / ("geminus,seed=1," + ("forced=scene" if forced == "scene" else "tau=0"))
        )
        records = [
            r
            for f in sorted(folder.glob("*.json"))
            for r in json.loads(f.read_text())["_checkpoint"]["records"]
        ]
        assert len(records) == N_TYPES
        for record in records:
            subset = SUBSETS[EMBEDDED_SCENARIO_TYPE_SUBSETS[record["scenario_name"]][0]]
            assert record["meta"]["expert_usage"] == (expected or {subset: 1.0})
            won = record["status"] in ("Completed", "Perfect") and not any(
                v for k, v in record["infractions"].items() if k != "min_speed_infractions"
            )
            row = report["forced"]["rows"]["geminus"][record["scenario_name"]]
            assert row[forced]["per_seed"] == [100.0 if won else 0.0]
            routed = report["scenario_types"]["geminus"][record["scenario_name"]]["success_rate_per_seed"][1]
            assert row["routed"]["per_seed"] == [routed]
    assert report["forced"]["seeds"] == [1] and set(report["forced"]["rows"]) == {"geminus"}
    assert set(report["expert_matrix"]["closed_loop_success"]["geminus"]) == {
        "routed", "scene", "global", "single_expert",
    }  # fmt: skip
    assert report["expert_matrix"]["open_loop_l2"] == matrix["mean"]
    text = (study / "report.md").read_text()
    assert "Pairwise comparisons" in text and "65.39" in text and "Ordering" in text and "## Power" in text
    assert "## Success per scenario type" in text and "## Closed-loop routing balance" in text
    assert "the forced rows" in text and "| Global Expert forced |" in text
    for png in (
        "ds_per_variant.png",
        "ds_vs_tau.png",
        "utilization_per_ability.png",
        "uncertainty_reliability.png",
    ):
        assert (study / png).stat().st_size > 1000


def test_the_budget_is_chosen_on_the_calibration_drives(study):
    from moedrive.study.budget import CALIBRATION_FIRST_INDEX

    report = json.loads((study / "report.json").read_text())
    budget = report["budget"]
    assert budget["candidates"] == [1, 2] and budget["seeds"] == [0] and budget["routes"] == N_TYPES
    assert budget["first_index"] == CALIBRATION_FIRST_INDEX
    for variant in ("single_expert", "geminus"):
        entry, ds = budget["variants"][variant], {}
        for epochs in (1, 2):  # each candidate's DS is its calibration results files' DS
            folder = study / "budget" / "closed_loop" / f"{variant},seed=0,epochs={epochs}"
            records = [
                r for f in sorted(folder.glob("*.json")) for r in json.loads(f.read_text())["_checkpoint"]["records"]
            ]  # fmt: skip
            assert len(records) == N_TYPES
            ds[epochs] = score_results({"_checkpoint": {"records": records}}, N_TYPES, abilities="embedded")[
                "driving_score"
            ]
            assert entry["calibration"][str(epochs)]["driving_score"] == pytest.approx(ds[epochs])
        chosen = 2 if ds[2] > ds[1] else 1  # the rule: the best, the fewer epochs on a tie
        assert entry["chosen_epochs"] == chosen == report["settings"]["epochs"][variant]
        assert ("gain_over_fewest" in entry) == (chosen == 2)
        for seed in (0, 1):  # every seed of the variant trained at its budget, in that budget's folder
            folder = Path(report["runs"][f"{variant},seed={seed}"])
            assert folder.parent == study / "runs" / f"e{chosen}"
            assert json.loads((folder / "metrics.json").read_text())["epoch"] + 1 == chosen
    # the calibration routes are not the held-out routes
    calib_ids = {
        r["route_id"]
        for f in (study / "budget" / "closed_loop").rglob("*.json")
        for r in json.loads(f.read_text())["_checkpoint"]["records"]
    }
    assert calib_ids and not calib_ids & {f"RouteScenario_{i}_rep0" for i in report["route_ids"]}
    assert "## Training budget" in (study / "report.md").read_text()
    assert (study / "budget_calibration.png").stat().st_size > 1000


def test_the_one_subset_control_trains_on_its_clips_and_drives_its_types(study):
    from moedrive.subsets import embedded_subset

    report = json.loads((study / "report.json").read_text())
    merging = sorted(t for t in EMBEDDED_SCENARIO_TYPE_SUBSETS if embedded_subset(t) == "merging")
    epochs = report["settings"]["epochs"]["single_expert"]
    (fit,) = (study / "controls" / "merging" / f"e{epochs}").glob(
        "experiment=single_expert,seed=1/metrics.json"
    )
    assert json.loads(fit.read_text())["overrides"]["data.dataset.subsets"] in ("[merging]", ["merging"])
    folder = study / "closed_loop" / "single_expert,seed=1,subset=merging"
    assert sorted(p.stem for p in folder.glob("*.json")) == merging  # its subset's types only
    rows = report["subset_controls"]["rows"]["merging"]
    assert report["subset_controls"]["seeds"] == [1] and sorted(rows) == merging
    for name in merging:
        (record,) = json.loads((folder / f"{name}.json").read_text())["_checkpoint"]["records"]
        won = record["status"] in ("Completed", "Perfect") and not any(
            v for k, v in record["infractions"].items() if k != "min_speed_infractions"
        )
        assert rows[name]["one_subset"]["per_seed"] == [100.0 if won else 0.0]
        full = report["scenario_types"]["single_expert"][name]["success_rate_per_seed"][1]
        assert rows[name]["single_expert"]["per_seed"] == [full]
    assert "## SingleExpert trained on one subset" in (study / "report.md").read_text()


def test_rerun_reuses_every_piece(study, capsys):
    from moedrive.study.cli import main

    before = {p: p.stat().st_mtime_ns for d in ("closed_loop", "budget") for p in (study / d).rglob("*.json")}
    ckpts = {p: p.stat().st_mtime_ns for p in (study / "runs").rglob("last.ckpt")}
    assert main(["--out", str(study), *ARGS]) == 0
    out = capsys.readouterr().out
    assert "complete" in out and "reused" in out
    assert {
        p: p.stat().st_mtime_ns for d in ("closed_loop", "budget") for p in (study / d).rglob("*.json")
    } == before
    assert any("budget" in str(p) for p in before)  # the calibration drives are reused too
    assert {p: p.stat().st_mtime_ns for p in (study / "runs").rglob("last.ckpt")} == ckpts

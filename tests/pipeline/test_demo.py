"""``moedrive demo`` in-process, its stages' work replaced by canned results: the exact commands each stage runs
(as before the pipeline was shared with the study) and the report's rows from known closed-loop scores."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from moedrive import demo
from moedrive.evaluation import report as demo_report
from moedrive.pipeline import runner, stages
from moedrive.subsets import SUBSETS

LABELS = ["expert", "zero_policy", "single_expert", "vanilla_moe", "scenario_moe", "geminus"]


def _scores(i: int) -> dict:
    """Known b2d scores of the i-th model (what evaluate_suite's score_results gives the demo)."""
    return {
        "driving_score": 90.123 - 7.77 * i,
        "success_rate": 80.0 - 5.5 * i,
        "multi_ability_mean": 70.555 - 3.3 * i,
        "abilities": {s: (None if (i == 1 and k == 2) else 10.0 * k + i) for k, s in enumerate(SUBSETS)},
        "routes_total": 20,
    }


class Canned:
    """Records every command, recording and drive call; answers with fixed figures."""

    def __init__(self, out: Path) -> None:
        self.out, self.commands, self.recorded, self.tasks = out, [], [], []

    def run(self, *args: str, threads=None, **_):
        self.commands.append((list(args), threads))
        if args[0] == "test":  # moedrive test writes metrics-test.json beside the checkpoint-less folder
            run_dir = Path(next(a for a in args if a.startswith("hydra.run.dir=")).split("=", 1)[1])
            run_dir.mkdir(parents=True)
            name = run_dir.name
            metrics = {"command": "test", "l2_avg": 1.0 + 0.1 * LABELS.index(name), "router_accuracy": None}
            metrics["l2"] = {"0.5": 0.25}
            if name == "geminus":
                metrics.update(router_accuracy=0.73456, expert_utilization={"global": 0.4, "merging": 0.6})
                metrics.update(router_accuracy_per_subset={SUBSETS[0]: 0.5}, router_accuracy_any=0.8)
                metrics.update(router_accuracy_any_per_subset={}, expert_utilization_per_subset={})
            (run_dir / "metrics.json").write_text(json.dumps(metrics))
        return type("Done", (), {"returncode": 0})()

    def record(self, data_dir, per_type, **kw):
        self.recorded.append((Path(data_dir), per_type, kw))
        return {"train_clips": 60, "val_clips": 10, "expert_failures": ["x"]}

    def drive(self, tasks, workers, reuse=True):
        self.tasks, self.workers, self.reuse = tasks, workers, reuse
        results = {}
        for task in tasks:
            label = task["label"]
            i = LABELS.index(label) if label in LABELS else 5
            scores = _scores(i)
            if label.startswith("geminus_tau"):
                scores.update(driving_score=10.0 * float(label[len("geminus_tau") :]), success_rate=1.5)
            log = ["global", "global", "global", "merging"] if label == "geminus" else []
            records = [{"scenario_name": "SimOnRampMerge", "meta": {"expert_log": log}}]
            results[task["key"]] = {"b2d_scores": scores, "_checkpoint": {"records": records}}
        return results


@pytest.fixture
def canned(tmp_path, monkeypatch):
    fake = Canned(tmp_path / "demo")
    monkeypatch.setattr(runner, "run", fake.run)
    monkeypatch.setattr("moedrive.sim.recorder.record_dataset", fake.record)
    monkeypatch.setattr(stages, "drive", fake.drive)
    monkeypatch.setattr(demo, "_qualitative", lambda *a: [])  # needs a trained checkpoint
    monkeypatch.setattr("moedrive.sim.render.render_route_gif", lambda *a, **k: None)
    monkeypatch.setattr("moedrive.sim.policies.PlannerPolicy.from_checkpoint", staticmethod(lambda p: None))
    return fake


def test_the_demo_runs_the_same_commands_as_before(canned):
    out = canned.out
    assert demo.main(["--out", str(out)]) == 0
    runs = out / "runs"
    assert canned.recorded == [(out / "data", 6, {"seed": 0, "val_routes_per_type": 1, "workers": 2})]
    data = str(out / "data")
    index = ["data", "index", data, "--val-clips", f"{data}/val_clips.txt", "--scenario-table", "embedded",
             "--no-teacher", "--cache", "--image-size", "64", "128"]  # fmt: skip
    fit = [
        "fit", "-m", "experiment=single_expert,vanilla_moe,scenario_moe,geminus", "data=embedded",
        f"data.dataset.root={data}", "data.dataset.max_samples=4000", "seed=0", "trainer.deterministic=true",
        "trainer.max_epochs=5", "optimizer.lr_milestones=[4]", "optimizer.lr_gamma=0.1", "+launcher=joblib",
        "hydra.launcher.n_jobs=2", "data.num_workers=0", "trainer.enable_progress_bar=false",
        f"hydra.sweep.dir={runs}", "resume=false",
    ]  # fmt: skip
    tests = [
        (["test", "trainer.enable_progress_bar=false", f"ckpt_path={runs}/experiment={v}/checkpoints/last.ckpt",
          f"hydra.run.dir={out}/test/{v}"], None)
        for v in demo.VARIANTS
    ]  # fmt: skip
    threads = max(1, (os.cpu_count() or 1) // 2)
    assert canned.commands == [(index, None), (fit, threads), *tests]
    # the closed loop: every model over all 22 held-out routes (2 per type, index 1000..), lock-step batches of 10
    assert [t["label"] for t in canned.tasks] == [
        *LABELS, "geminus_tau0.0", "geminus_tau0.25", "geminus_tau0.75", "geminus_tau1.01"
    ]  # fmt: skip
    assert canned.workers == 2 and canned.reuse is False
    for task in canned.tasks:
        assert len(task["routes"]) == 22 and task["batch"] == 10
        assert task["routes"][:2] == [
            {"sim_type": "SimOnRampMerge", "seed": 1000, "route_id": 1000},
            {"sim_type": "SimOnRampMerge", "seed": 1001, "route_id": 1001},
        ]
        assert task["out_json"] == str(out / "closed_loop" / f"{task['label']}.json")
    assert (
        canned.tasks[-1]["tau"] == 1.01
        and canned.tasks[-1]["ckpt"] == f"{runs}/experiment=geminus/checkpoints/last.ckpt"
    )


def test_one_worker_trains_in_one_process_with_a_progress_bar(canned):
    assert demo.main(["--out", str(canned.out), "--workers", "1", "--epochs", "1", "--taus", "0.3"]) == 0
    fit, threads = canned.commands[1]
    assert threads is None
    assert fit[8:] == ["trainer.max_epochs=1", "optimizer.lr_milestones=[]", "optimizer.lr_gamma=0.1",
                       "trainer.enable_progress_bar=true", f"hydra.sweep.dir={canned.out / 'runs'}", "resume=false"]  # fmt: skip
    assert [t["label"] for t in canned.tasks][-1] == "geminus_tau0.3"


def test_the_report_holds_the_drive_and_test_figures(canned):
    out = canned.out
    assert demo.main(["--out", str(out), "--taus", "0.0,1.01"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert list(report["closed_loop"]) == LABELS
    assert report["closed_loop"]["geminus"] == {
        "driving_score": pytest.approx(90.123 - 38.85),
        "success_rate": 52.5,
        "multi_ability_mean": pytest.approx(70.555 - 16.5),
        "abilities": {s: 10.0 * k + 5 for k, s in enumerate(SUBSETS)},
        "routes": 20,
    }
    assert report["tau_sweep_closed_loop"] == [
        {"tau": 0.0, "driving_score": 0.0, "success_rate": 1.5},
        {"tau": 0.5, "driving_score": pytest.approx(51.273), "success_rate": 52.5},
        {"tau": 1.01, "driving_score": pytest.approx(10.1), "success_rate": 1.5},
    ]
    assert report["open_loop"]["geminus"] == {"l2_avg": 1.5, "router_accuracy": 0.73456, "l2": {"0.5": 0.25}}
    # geminus drove 3 of its 4 steps with the Global Expert, on a merging route
    assert report["closed_loop_utilization"]["overall"] == {"global": 0.75, "merging": 0.25}
    assert report["closed_loop_utilization"]["merging"] == {"global": 0.75, "merging": 0.25}
    meta = report["meta"]
    assert (meta["train_clips"], meta["val_clips"], meta["expert_failures_while_recording"]) == (60, 10, 1)
    assert (meta["eval_routes"], meta["epochs"]) == (22, 5)  # 2 held-out routes per type
    assert list(meta["timings"]) == [
        "record + index",
        "train 4 variants",
        "open-loop test",
        "closed loop",
        "figures",
    ]
    md = (out / "report.md").read_text().splitlines()
    assert "| GEMINUS (1+2+3) | 51.27 | 52.50 | 54.06 | 5.00 | 15.00 | 25.00 | 35.00 | 45.00 | 20 |" in md
    assert "| Zero-waypoint policy | 82.35 | 74.50 | 67.26 | 1.00 | 11.00 | - | 31.00 | 41.00 | 20 |" in md
    assert "| GEMINUS (1+2+3) | 1.500 | 0.250 | nan | nan | nan | 73.46 |" in md
    assert "| SingleExpert-E2E | 1.200 | 0.250 | nan | nan | nan | - |" in md
    assert "| strict | 73.46% | 50.00% | - | - | - | - |" in md  # Table IV of GEMINUS's open-loop test
    assert "| merging | 60.00% | - | - | - | - | - |" in md  # Table V
    assert (out / "ds_vs_tau.png").stat().st_size > 0 and (
        out / "utilization_per_ability.png"
    ).stat().st_size > 0


def test_report_rows_of_fixed_figures_are_the_demo_layout():
    rows = {label: demo_report.closed_loop_row(_scores(i)) for i, label in enumerate(LABELS)}
    table = demo_report.closed_loop_table(rows).splitlines()
    assert table[0] == (
        "| Method | Driving Score | Success Rate (%) | MultiAbility Mean (%) | Merging | Overtaking | "
        "Emergency Brake | Give Way | Traffic Sign | Routes |"
    )
    assert table[1] == "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"
    assert (
        table[2]
        == "| Rule-based expert (privileged) | 90.12 | 80.00 | 70.56 | 0.00 | 10.00 | 20.00 | 30.00 | 40.00 | 20 |"
    )
    assert len(table) == 2 + len(LABELS)
    open_loop = demo_report.open_loop_rows(
        {
            "geminus": {
                "l2_avg": 0.81234,
                "router_accuracy": 0.5,
                "l2": {"0.5": 0.2, "1.0": 0.55555, "1.5": 1.0, "2.0": 1.49999},
            }
        }
    ).splitlines()
    assert (
        open_loop[0]
        == "| Method | Avg. L2 (m) | L2 0.5 s | L2 1.0 s | L2 1.5 s | L2 2.0 s | Router accuracy (%) |"
    )
    assert open_loop[2] == "| GEMINUS (1+2+3) | 0.812 | 0.200 | 0.556 | 1.000 | 1.500 | 50.00 |"

"""GEMINUS trained on synthetic data: the threshold moves samples to and from the Global Expert, and the
scenario-aware router learns the subsets (issue "Core", Done-when lines 3)."""

from __future__ import annotations

import pytest

from moedrive.testing import QUIET, moedrive_in_process, read_metrics

pytestmark = pytest.mark.slow  # started first by the workers of `make test` (tests/conftest.py)

DATA = ["data=synthetic", "data.dataset.num_samples={train:640,val:200,test:400}"]


@pytest.fixture(scope="module")
def geminus_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("geminus")
    # the paper layout (each expert owns its join); in process: what is shown is the figures, not the process
    moedrive_in_process(
        "fit", "experiment=geminus", *DATA, "trainer.max_epochs=6", f"hydra.run.dir={run_dir}", *QUIET
    )
    return run_dir


def _test(run_dir, tmp_path, *overrides):
    out = tmp_path / "test"
    ckpt = run_dir / "checkpoints" / "last.ckpt"
    moedrive_in_process(
        "test", "experiment=geminus", *DATA, f"ckpt_path={ckpt}", f"hydra.run.dir={out}", *QUIET, *overrides
    )
    metrics = read_metrics(out)
    assert metrics["stage"] == "test" and metrics["num_samples"] == 400
    return metrics


def test_router_learns_the_synthetic_subsets(geminus_run, tmp_path):
    metrics = _test(geminus_run, tmp_path)
    assert metrics["tau"] == 0.5
    assert metrics["router_accuracy"] > 0.9
    assert metrics["router_accuracy_any"] >= metrics["router_accuracy"]
    assert (tmp_path / "test" / "tables.md").read_text().count("|") > 20


def test_tau_zero_sends_everything_to_the_global_expert(geminus_run, tmp_path):
    metrics = _test(geminus_run, tmp_path, "model.router.tau=0.0")
    assert metrics["expert_utilization"]["global"] == 1.0


def test_tau_above_one_never_uses_the_global_expert(geminus_run, tmp_path):
    metrics = _test(geminus_run, tmp_path, "model.router.tau=1.01")
    assert metrics["expert_utilization"]["global"] == 0.0
    assert sum(metrics["expert_utilization"].values()) == pytest.approx(1.0)

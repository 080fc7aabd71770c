"""Extension points a plugin relies on, exercised through installed plugin packages and the CLI.

``plugins/moedrive-test-plugin`` (installed by ``make install``) registers a dataset (``scenario_subset``) and a
router with its own auxiliary-loss weight (``entropy_gate``, ``entropy_weight``); a fake distribution on
``PYTHONPATH`` stands for a broken plugin.
"""

from __future__ import annotations

import csv
import math
import textwrap

import pytest

from moedrive.registry import DATASETS, ROUTERS
from moedrive.subsets import SUBSETS
from moedrive.testing import QUIET, moedrive_in_process, read_metrics, run_moedrive

pytestmark = pytest.mark.skipif(
    "scenario_subset" not in DATASETS, reason="needs plugins/moedrive-test-plugin installed (make install)"
)


def test_plugin_dataset_and_router_with_its_own_loss_weight_train_in_a_fit(tmp_path):
    moedrive_in_process(
        "fit", "experiment=vanilla_moe", "data=scenario_subset", "model/image_encoder=small",
        "model/router=entropy_gate", "model.router.entropy_weight=0.5", "data.dataset.scenarios=[merging,give_way]",
        "data.dataset.num_samples={train:64,val:48,test:16}", "data.batch_size=32", "trainer.max_epochs=1",
        f"hydra.run.dir={tmp_path}", *QUIET,
    )  # fmt: skip
    # the dataset: exactly the synthetic validation samples labelled merging or give_way
    from moedrive_test_plugin.parts import ScenarioSubset, ScenarioSubsetConfig

    config = ScenarioSubsetConfig(
        num_samples={"train": 64, "val": 48, "test": 16}, scenarios=["merging", "give_way"]
    )
    expected, train = ScenarioSubset(config, "val"), ScenarioSubset(config, "train")
    labels = {SUBSETS[int(expected.base.scenario[i])] for i in expected.indices}
    assert labels == {"merging", "give_way"} and 0 < len(expected) < 48
    metrics = read_metrics(tmp_path)
    assert metrics["num_samples"] == len(expected)
    assert list(metrics["expert_utilization"]) == ["gate_0", "gate_1", "gate_2"]
    # the router's term is weighted by its own config: loss = adaptive + 0.5 * entropy + 0.05 * speed
    with (tmp_path / "logs" / "metrics.csv").open() as handle:
        rows = [r for r in csv.DictReader(handle) if r.get("train/loss")]
    assert len(rows) == math.ceil(len(train) / 32)  # one logged step per batch of the filtered split
    for row in rows:
        adaptive, entropy, speed = (float(row[f"train/{k}"]) for k in ("adaptive", "entropy", "speed"))
        assert 0 < entropy <= 1
        assert float(row["train/loss"]) == pytest.approx(adaptive + 0.5 * entropy + 0.05 * speed, rel=1e-5)


def test_plugin_dataset_options_are_typed_at_composition():
    result = moedrive_in_process("fit", "data=scenario_subset", "data.dataset.seed=abc", check=False)
    assert result.returncode == 2
    last = result.stderr.strip().splitlines()[-1]  # with tracebacks shown (HYDRA_FULL_ERROR=1)
    assert last.startswith("moedrive: error:") and "data.dataset.seed" in last and "Integer" in last


def test_plugins_list_matches_substrings_and_globs():
    assert ROUTERS.list("rout") == ["random_routing"]
    assert ROUTERS.list("*_aware") == ["dual_aware", "scenario_aware"]
    out = moedrive_in_process("plugins", "list", "subset").stdout
    assert "scenario_subset" in out and "plugin moedrive-test-plugin" in out and "dual_aware" not in out


@pytest.fixture
def broken_plugin(tmp_path, monkeypatch):
    """(Subprocesses: entry points are read once per process.) A distribution whose moedrive.plugins entry point names a module that does not exist."""
    dist = tmp_path / "broken_parts-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: broken-parts\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(
        textwrap.dedent(
            """\
            [moedrive.plugins]
            broken = not_a_module_anywhere.parts
            """
        )
    )
    monkeypatch.setenv("PYTHONPATH", str(tmp_path))
    return "broken"


def test_a_broken_plugin_is_named_and_can_be_skipped(broken_plugin, monkeypatch):
    listing = run_moedrive("plugins", "list", check=False)
    assert listing.returncode == 1  # the listing works, and says something is wrong
    assert "dual_aware" in listing.stdout and "random_routing" in listing.stdout
    assert "'broken'" in listing.stderr and "not_a_module_anywhere" in listing.stderr
    assert "MOEDRIVE_DISABLE_PLUGINS=broken" in listing.stderr

    fit = run_moedrive("fit", "data=synthetic", check=False)
    assert fit.returncode == 2
    assert "'broken'" in fit.stderr and "plugins.disable=[broken]" in fit.stderr

    shown = run_moedrive("fit", "data=synthetic", "plugins.disable=[broken]", "--cfg", "job")
    assert "disable:\n  - broken" in shown.stdout
    monkeypatch.setenv("MOEDRIVE_DISABLE_PLUGINS", "broken-parts")  # the distribution's name works too
    listing = run_moedrive("plugins", "list")
    assert "disabled" in listing.stdout and "random_routing" in listing.stdout

"""The tau sweep: one evaluation pass re-routed for each threshold equals separate evaluations with that tau."""

from __future__ import annotations

import json
import sys

import lightning as L
import pytest
import torch
from torch.utils.data import DataLoader, default_collate

from moedrive.data.synthetic import SyntheticConfig, SyntheticDrivingDataset
from moedrive.evaluation.tau_sweep import (
    DEFAULT_TAUS,
    TauSweepError,
    collect_routing_pass,
    metrics_for_tau,
    sweep,
    write_sweep,
)
from moedrive.training.module import MoEDriveModule

DUAL_AWARE = {"name": "dual_aware", "hidden": [32]}
ROUTING_KEYS = (  # figures that count decisions: equal to separate evaluations whatever the float precision
    "router_accuracy",
    "router_accuracy_any",
    "router_accuracy_per_subset",
    "router_accuracy_any_per_subset",
    "expert_utilization",
    "expert_utilization_per_subset",
    "num_samples",
    "tau",
)
L2_KEYS = ("l2", "l2_avg")


def tiny_module(router: dict = DUAL_AWARE, seed: int = 0, spread: float = 300.0) -> MoEDriveModule:
    """A small random GEMINUS whose router classifier is scaled so that U(x) spreads over the thresholds."""
    torch.manual_seed(seed)
    model = {
        "image_encoder": {"name": "timm", "backbone": "test_resnet", "num_features": 64},
        "measurement_encoder": {"name": "tcp_measurement"},
        "router": router,
        "experts": {"name": "gru", "hidden": 64, "feature_dim": 32, "value_hidden": 32},
        "join": [64, 64],
        "speed_head": [32],
    }
    module = MoEDriveModule(model=model)
    classifier = getattr(module.policy.router, "classifier", None)
    if classifier is not None:
        with torch.no_grad():
            classifier[-1].weight.mul_(spread)
    return module


def to_float64(samples: list[dict]) -> dict:
    batch = default_collate(samples)
    return {k: v.double() if v.is_floating_point() else v for k, v in batch.items()}


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Tiny models: one intra-op thread is as fast on an idle machine and many times faster on a busy one
    (OpenMP workers of a small conv spin against other processes)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def dataset() -> SyntheticDrivingDataset:
    config = SyntheticConfig(num_samples={"test": 64}, image_size=[32, 64], overlap_fraction=0.3)
    return SyntheticDrivingDataset(config, "test")


@pytest.fixture(scope="module")
def float64_module() -> MoEDriveModule:
    module = tiny_module()
    module.double()
    module.policy.image_encoder.float()
    return module


@pytest.fixture(scope="module")
def record(dataset):
    return collect_routing_pass(tiny_module(), DataLoader(dataset, batch_size=64))


@pytest.fixture(scope="module")
def trainer() -> L.Trainer:
    return L.Trainer(
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
    )


def separate_evaluation(module: MoEDriveModule, loader: DataLoader, trainer: L.Trainer, tau: float) -> dict:
    """An ordinary evaluation with ``tau``: the module's own test loop."""
    module.policy.router.tau = float(tau)
    trainer.test(module, dataloaders=loader, verbose=False)
    return module.last_metrics["test"]


def differences(a, b, path: str = "") -> list[tuple[str, float]]:
    """(key path, |a - b|) for every number of two metrics trees; None must match None."""
    if isinstance(a, dict):
        assert set(a) == set(b), (path, set(a) ^ set(b))
        return [d for k in a for d in differences(a[k], b[k], f"{path}.{k}")]
    if a is None or b is None:
        assert a is None and b is None, (path, a, b)
        return []
    return [(path, abs(float(a) - float(b)))]


def test_sweep_equals_eleven_separate_evaluations(dataset, float64_module, trainer):
    """THE property: for every tau and every key, sweep == a separate evaluation, to 1e-9.

    Run in float64 (image encoder aside, which both sides run identically once per batch): the routed
    expert's trajectory then does not depend on which other samples share its expert group, so any
    difference would be a logic error, not round-off. (float32: see the next test.)
    """
    module = float64_module
    loader = DataLoader(dataset, batch_size=24, collate_fn=to_float64)  # 24 + 24 + 16: a partial batch too

    record = collect_routing_pass(module, loader)
    assert record.waypoints.dtype == torch.float64
    results = sweep(record)
    assert list(results) == [str(t) for t in DEFAULT_TAUS] == ["0.0", "0.1", "0.2", "0.3", "0.4", "0.5",
                                                               "0.6", "0.7", "0.8", "0.9", "1.0"]  # fmt: skip
    shares = [m["expert_utilization"]["global"] for m in results.values()]
    assert len(set(shares)) >= 4 and any(0 < s < 1 for s in shares), f"degenerate routing: {shares}"
    assert len({m["l2_avg"] for m in results.values()}) >= 4

    worst = 0.0
    for key, metrics in results.items():
        reference = separate_evaluation(module, loader, trainer, float(key))
        assert reference["tau"] == metrics["tau"] == float(key)
        diffs = differences({k: reference[k] for k in metrics}, metrics)
        assert len(diffs) > 50
        bad = [(path, d) for path, d in diffs if d > 1e-9]
        assert not bad, f"tau={key}: {bad[:5]}"
        worst = max([worst] + [d for _, d in diffs])
    print(f"worst difference over 11 thresholds: {worst:.3g}")


def test_float32_sweep_matches_separate_evaluations(dataset, trainer):
    """As deployed (float32): routing figures are identical; L2 agrees to float32 round-off.

    The bank decodes each expert's group of samples as one matrix product, and BLAS kernels for a few rows
    round differently from those for many, so a sample's float32 trajectory moves by ~1e-7 m with the size of
    its group. The sweep's groups differ from a separate evaluation's at intermediate tau.
    """
    module = tiny_module()
    loader = DataLoader(dataset, batch_size=24)
    results = sweep(collect_routing_pass(module, loader), taus=(0.0, 0.25, 1.0))
    for key, metrics in results.items():
        reference = separate_evaluation(module, loader, trainer, float(key))
        routing = differences({k: reference[k] for k in ROUTING_KEYS}, {k: metrics[k] for k in ROUTING_KEYS})
        assert max(d for _, d in routing) <= 1e-9, key
        l2 = differences({k: reference[k] for k in L2_KEYS}, {k: metrics[k] for k in L2_KEYS})
        assert max(d for _, d in l2) <= 1e-6, (key, l2)


def test_all_experts_record_gives_the_same_figures(dataset, float64_module):
    module = float64_module
    loader = DataLoader(dataset, batch_size=24, collate_fn=to_float64)
    candidates = collect_routing_pass(module, loader)
    everything = collect_routing_pass(module, loader, experts="all")
    names = module.expert_names
    assert everything.waypoints.shape == (len(names), 64, 4, 2)
    assert candidates.waypoints.shape == (2, 64, 4, 2)
    fallback, confident = candidates.experts
    assert torch.equal(fallback, torch.zeros(64, dtype=torch.long))  # the Global Expert
    assert torch.equal(confident, candidates.probs.argmax(-1) + 1)  # the argmax scene expert
    for tau in (0.0, 0.25, 0.4, 1.0):
        diffs = differences(metrics_for_tau(candidates, tau), metrics_for_tau(everything, tau, names))
        assert max(d for _, d in diffs) <= 1e-9


def test_extreme_thresholds_and_tau_independent_accuracy(record):
    results = sweep(record, taus=(0.0, 0.3, 1.01))
    everyone, nobody = results["0.0"], results["1.01"]
    assert everyone["expert_utilization"]["global"] == 1.0
    assert nobody["expert_utilization"]["global"] == 0.0
    for subset, shares in everyone["expert_utilization_per_subset"].items():
        assert shares["global"] == 1.0, subset
        assert nobody["expert_utilization_per_subset"][subset]["global"] == 0.0
    for metrics in results.values():  # shares sum to one; argmax accuracy ignores tau
        assert sum(metrics["expert_utilization"].values()) == pytest.approx(1.0)
        assert metrics["router_accuracy"] == everyone["router_accuracy"]
        assert metrics["router_accuracy_any_per_subset"] == everyone["router_accuracy_any_per_subset"]
    assert record.num_samples == 64 and nobody["num_samples"] == 64


def test_collect_encodes_and_decodes_once_per_batch(dataset):
    """No second decoding: one image-encoder call and one bank call per batch, none of them the all-expert one."""
    module = tiny_module()
    calls = {"encoder": 0, "bank": 0, "bank_all": 0}

    def count_encoder(mod, args):
        calls["encoder"] += 1

    def count_bank(mod, args):
        calls["bank"] += 1
        calls["bank_all"] += args[2] is None if len(args) > 2 else 0

    module.policy.image_encoder.register_forward_pre_hook(count_encoder)
    module.policy.experts.register_forward_pre_hook(count_bank)
    module.train()
    collect_routing_pass(module, DataLoader(dataset, batch_size=24))
    assert calls == {"encoder": 3, "bank": 3, "bank_all": 0}
    assert module.training  # mode restored
    assert module.policy.experts.config.value_head  # heads switched back on


def test_routers_without_a_threshold_are_refused(dataset):
    loader = DataLoader(dataset, batch_size=48)
    for router, cls in (({"name": "scenario_aware", "hidden": [32]}, "ScenarioAwareRouter"), ({"name": "single"}, "SingleRouter")):  # fmt: skip
        with pytest.raises(TauSweepError, match=cls) as info:
            collect_routing_pass(tiny_module(router), loader)
        assert "dual_aware" in str(info.value) and "tau" in str(info.value)


def test_reports_are_written(record, tmp_path):
    results = sweep(record)
    paths = write_sweep(results, tmp_path / "out", title="tiny")
    assert json.loads(paths["json"].read_text()) == json.loads(json.dumps(results))
    table = paths["markdown"].read_text()
    assert "| tau | Avg. L2 (m) |" in table and "Global Expert (%)" in table and "Traffic Sign (%)" in table
    assert sum(line.startswith("| 0.") or line.startswith("| 1.") for line in table.splitlines()) == 11
    for key in ("metrics_plot", "utilization_plot"):
        assert paths[key].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and paths[key].stat().st_size > 10_000


def test_a_full_disk_keeps_the_previous_reports(record, tmp_path, monkeypatch):
    """Each output through the atomic writer: a write failing midway (ENOSPC) leaves the earlier file whole."""
    import errno
    import io

    from moedrive import runs
    from moedrive.runs import FileWriteError

    results = sweep(record)
    paths = write_sweep(results, tmp_path, title="first")
    before = {key: path.read_bytes() for key, path in paths.items()}

    class FullDisk(io.FileIO):
        def write(self, data):
            super().write(data[: len(data) // 2])  # half of it lands, then the disk is full
            raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(runs, "open", lambda path, mode="r", *a, **k: FullDisk(path, "wb"), raising=False)
    with pytest.raises(FileWriteError) as caught:
        write_sweep(results, tmp_path, title="second")
    assert str(caught.value) == (
        f"could not write tau sweep {paths['json']}: No space left on device; the previous tau_sweep.json is kept"
    )
    assert caught.value.disk_full
    assert {key: path.read_bytes() for key, path in paths.items()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        p.name for p in paths.values()
    )  # no temp file
    monkeypatch.undo()
    plot = write_sweep(results, tmp_path, title="second")["metrics_plot"]  # each plot is written the same way
    monkeypatch.setattr(runs, "open", lambda path, mode="r", *a, **k: FullDisk(path, "wb"), raising=False)
    from moedrive.evaluation.tau_sweep import plot_metrics_vs_tau

    png = plot.read_bytes()
    with pytest.raises(FileWriteError, match="could not write figure .*metrics_vs_tau.png: No space left"):
        plot_metrics_vs_tau(results, plot)
    assert plot.read_bytes() == png


@pytest.mark.parametrize(
    ("arg", "message"),
    [
        ("taus=[0.0,nan]", "taus='[0.0,nan]': nan is not a threshold (each must be a finite number >= 0)"),
        ("taus=[-1]", "taus='[-1]': -1.0 is not a threshold (each must be a finite number >= 0)"),
        ("device=abc", "device='abc': expected auto, cpu, cuda, cuda:N or mps"),
    ],
)
def test_cli_bad_values_are_one_line(capsys, arg, message):
    from moedrive.cli.main import main

    assert main(["tau-sweep", "ckpt_path=/no/such.ckpt", arg]) == 2
    err = capsys.readouterr().err
    assert err == f"moedrive tau-sweep: error: {message}\n"


def test_cli_sweep_of_a_fitted_checkpoint(tmp_path, monkeypatch, capsys):
    """``moedrive tau-sweep`` on a checkpoint from a short ``moedrive fit``; its tau=0.5 equals ``moedrive test``."""
    from moedrive.cli.main import main

    monkeypatch.setattr(sys, "argv", list(sys.argv))  # the Hydra verbs rewrite sys.argv
    monkeypatch.chdir(tmp_path)
    common = ["experiment=geminus", "data=synthetic", "data.dataset.num_samples={train:64,val:32,test:32}"]
    quiet = ["trainer.enable_progress_bar=false"]
    fit = ["trainer.max_epochs=1", "trainer.limit_train_batches=2", "trainer.limit_val_batches=1"]
    assert main(["fit", *common, *fit, *quiet, f"hydra.run.dir={tmp_path / 'run'}"]) == 0
    ckpt = tmp_path / "run" / "checkpoints" / "last.ckpt"
    assert ckpt.is_file()
    assert main(["test", *common, *quiet, f"ckpt_path={ckpt}", f"hydra.run.dir={tmp_path / 'test'}"]) == 0
    tested = json.loads((tmp_path / "test" / "metrics.json").read_text())

    assert main(["tau-sweep", *common, f"ckpt_path={ckpt}", "taus=[0.0,0.5,1.0]"]) == 0
    out = tmp_path / "outputs" / "tau_sweep" / "geminus_synthetic"  # the default out_dir
    assert str(out / "tau_sweep.json") in capsys.readouterr().out
    results = json.loads((out / "tau_sweep.json").read_text())
    assert list(results) == ["0.0", "0.5", "1.0"]
    for name in ("tau_sweep.md", "metrics_vs_tau.png", "utilization_vs_tau.png"):
        assert (out / name).stat().st_size > 0
    routing = differences({k: tested[k] for k in ROUTING_KEYS}, {k: results["0.5"][k] for k in ROUTING_KEYS})
    assert max(d for _, d in routing) <= 1e-9
    assert results["0.5"]["l2_avg"] == pytest.approx(tested["l2_avg"], abs=1e-6)

    # no experiment=: the checkpoint's own config is the base, the command line's tau on top
    assert main(["tau-sweep", f"ckpt_path={ckpt}", "taus=[0.5]", "out_dir=own"]) == 0
    own = json.loads((tmp_path / "own" / "tau_sweep.json").read_text())
    assert own["0.5"]["l2_avg"] == pytest.approx(results["0.5"]["l2_avg"], abs=1e-9)

    assert main(["tau-sweep", *common, "out_dir=elsewhere"]) == 2  # no checkpoint
    assert "ckpt_path" in capsys.readouterr().err
    scenario_moe = ["experiment=scenario_moe", *common[1:]]
    assert main(["tau-sweep", *scenario_moe, f"ckpt_path={ckpt}", "out_dir=elsewhere"]) == 2
    assert "model.router.name: 'dual_aware' -> 'scenario_aware'" in capsys.readouterr().err

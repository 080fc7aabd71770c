"""The user-facing command lines of the core issue: in this process (``moedrive.cli.main.main``) where the
figures and files are the point; in subprocesses where the process is (DDP, kill -9, the same seed in a fresh interpreter)."""

from __future__ import annotations

import signal
import subprocess
import time
from pathlib import Path

import pytest
import torch

from moedrive.pipeline import runner
from moedrive.testing import QUIET, moedrive_in_process, read_metrics, run_moedrive

pytestmark = pytest.mark.slow  # started first by the workers of `make test` (tests/conftest.py)

TINY = ["data.dataset.num_samples={train:64,val:32,test:32}", "trainer.max_epochs=1", *QUIET]
METRIC_KEYS = {"l2", "l2_avg", "router_accuracy", "expert_utilization"}


def test_bad_router_name_fails_with_a_hint(tmp_path):
    result = moedrive_in_process(
        "fit", "experiment=geminus", "data=synthetic", "model/router=dual_awar", check=False
    )
    assert result.returncode != 0
    assert "dual_aware" in result.stderr and "Did you mean 'dual_aware'?" in result.stderr


def test_plugins_list_shows_builtins_and_the_example_plugin():
    out = moedrive_in_process("plugins", "list").stdout
    for name in ("timm", "tcp_measurement", "single", "topk", "scenario_aware", "dual_aware", "gru", "lora"):
        assert f" {name} " in out
    plugin_line = next(line for line in out.splitlines() if "random_routing" in line)
    assert "plugin moedrive-example-plugin" in plugin_line and plugin_line.startswith("model/router")


def test_ablation_multirun_writes_four_runs_with_metrics(tmp_path):
    sweep = tmp_path / "sweep"
    result = moedrive_in_process(
        "fit", "-m", "experiment=single_expert,vanilla_moe,scenario_moe,geminus", "data=synthetic",
        f"hydra.sweep.dir={sweep}", *TINY,
    )  # fmt: skip
    expected_experts = {
        "single_expert": ["global"],
        "vanilla_moe": [f"expert_{i}" for i in range(5)],
        "scenario_moe": ["merging", "overtaking", "emergency_brake", "give_way", "traffic_sign"],
        "geminus": ["global", "merging", "overtaking", "emergency_brake", "give_way", "traffic_sign"],
    }
    for experiment, experts in expected_experts.items():
        run_dir = sweep / f"experiment={experiment}"
        metrics = read_metrics(run_dir)
        assert set(metrics) >= METRIC_KEYS
        assert list(metrics["l2"]) == ["0.5", "1.0", "1.5", "2.0"]
        assert metrics["l2_avg"] == pytest.approx(sum(metrics["l2"].values()) / 4)
        assert list(metrics["expert_utilization"]) == experts
        assert sum(metrics["expert_utilization"].values()) == pytest.approx(1.0)
        has_router = experiment in ("scenario_moe", "geminus")
        assert (metrics["router_accuracy"] is not None) == has_router
        assert (run_dir / "config.yaml").is_file() and (run_dir / "checkpoints" / "last.ckpt").is_file()
        assert (run_dir / "checkpoints" / "best.ckpt").is_file()
    assert "| experiment=geminus |" in result.stdout and (sweep / "ablation.md").is_file()


def test_checkpoints_load_weights_only_with_plain_hyperparameters(tmp_path):
    moedrive_in_process(
        "fit", "experiment=geminus_lora", "data=synthetic", f"hydra.run.dir={tmp_path}", *TINY
    )
    checkpoint = torch.load(tmp_path / "checkpoints" / "last.ckpt", weights_only=True, map_location="cpu")
    assert checkpoint["hyper_parameters"]["model"]["experts"]["name"] == "lora"
    assert type(checkpoint["hyper_parameters"]["model"]) is dict


def test_example_plugin_router_trains_in_a_real_fit(tmp_path):
    moedrive_in_process("fit", "experiment=vanilla_moe", "model/router=random_routing", "data=synthetic",
                        f"hydra.run.dir={tmp_path}", *TINY)  # fmt: skip
    utilization = read_metrics(tmp_path)["expert_utilization"]
    assert list(utilization) == [f"random_{i}" for i in range(5)]
    assert sum(utilization.values()) == pytest.approx(1.0) and min(utilization.values()) > 0


def test_ddp_cpu_with_two_processes_finishes_an_epoch(tmp_path):
    result = run_moedrive(
        "fit", "experiment=geminus", "data=synthetic", "trainer=ddp_cpu", "trainer.devices=2",
        f"hydra.run.dir={tmp_path}", *TINY,
    )  # fmt: skip
    metrics = read_metrics(tmp_path)
    assert metrics["epoch"] == 0 and metrics["num_samples"] == 32  # validation gathered over both ranks
    assert "GLOBAL_RANK: 1" in result.stdout + result.stderr or "Initializing distributed" in result.stderr
    logged = (tmp_path / "logs" / "metrics.csv").read_text()
    assert "train/loss" in logged


def test_fit_killed_mid_epoch_resumes_to_the_same_step_count(tmp_path):
    args = [
        "fit", "experiment=single_expert", "data=synthetic", "data.dataset.num_samples={train:320,val:32,test:32}",
        "data.batch_size=16", "trainer.max_epochs=2", "checkpoint.every_n_train_steps=5", *QUIET,
    ]  # fmt: skip
    reference = tmp_path / "reference"
    moedrive_in_process(*args, f"hydra.run.dir={reference}")
    steps = read_metrics(reference)["global_step"]
    assert steps == 2 * 320 // 16

    killed = tmp_path / "killed"
    held = tmp_path / "held"  # HoldAtStep: killed at step 10 exactly, however loaded the machine is
    hold = ["+callbacks.hold._target_=moedrive.testing.HoldAtStep", "+callbacks.hold.step=10",
            f"+callbacks.hold.marker={held}"]  # fmt: skip
    proc = runner.start(
        *args, *hold, f"hydra.run.dir={killed}", stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None and not held.exists():
        time.sleep(0.05)
    assert proc.poll() is None and held.exists(), "the fit never reached step 10"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    last = killed / "checkpoints" / "last.ckpt"
    assert last.exists() and not (killed / "metrics.json").exists()
    assert torch.load(last, weights_only=True, map_location="cpu")["global_step"] == 10  # within epoch 0

    resumed = moedrive_in_process(*args, f"hydra.run.dir={killed}")
    assert "resuming from" in resumed.stdout + resumed.stderr
    assert read_metrics(killed)["global_step"] == steps


def test_same_seed_gives_the_same_open_loop_figures(tmp_path):
    args = ["fit", "experiment=geminus", "data=synthetic", "trainer.deterministic=true", "seed=3", *TINY]
    first, second = tmp_path / "a", tmp_path / "b"
    run_moedrive(*args, f"hydra.run.dir={first}")  # a fresh interpreter
    moedrive_in_process(*args, f"hydra.run.dir={second}")  # one that has run other tests' fits before
    a, b = read_metrics(first), read_metrics(second)
    assert a["l2"] == b["l2"] and a["router_accuracy"] == b["router_accuracy"]
    assert a["expert_utilization"] == b["expert_utilization"]


def _checkpoint_with_dataset(path: Path, **dataset) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"state_dict": {}, "datamodule_hyper_parameters": {"dataset": dataset}}, path)
    return path


def test_drive_refuses_a_checkpoint_of_another_image_size_or_camera_naming_both(tmp_path, capsys):
    from moedrive.cli.main import main

    # a run folder's name holds '=': `--ckpt PATH` keeps it a path (it was read as an assignment)
    synthetic = _checkpoint_with_dataset(
        tmp_path / "experiment=geminus,seed=1" / "last.ckpt", name="synthetic", image_size=[32, 64]
    )
    assert main(["drive", "--ckpt", str(synthetic), "--routes-per-type", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert f"{synthetic}: trained on 32x64 images from camera 'synthetic'" in err
    assert "the simulator renders 64x128 images from camera 'rgb_front'" in err

    front = _checkpoint_with_dataset(
        tmp_path / "b2d.ckpt", name="bench2drive", camera="rgb_front", image_size=[256, 900], crop=None
    )
    assert main(["drive", f"ckpt_path={front}", "--camera-height", "256", "--no-progress"]) == 2
    assert "trained on 256x900 images from camera 'rgb_front'; the simulator renders 256x128" in (
        capsys.readouterr().err
    )
    other_camera = _checkpoint_with_dataset(
        tmp_path / "tcp.ckpt", name="bench2drive", camera="tcp_three", image_size=[64, 128]
    )
    assert main(["drive", "--ckpt", str(other_camera), "--no-progress"]) == 2
    assert "from camera 'tcp_three'; the simulator renders 64x128 images from camera 'rgb_front'" in (
        capsys.readouterr().err
    )

    from moedrive.cli.sim import check_checkpoint_camera
    from moedrive.sim.camera import CameraConfig

    same = _checkpoint_with_dataset(
        tmp_path / "sim.ckpt", name="bench2drive", camera="rgb_front", image_size=[64, 128], crop=None
    )
    assert check_checkpoint_camera(same, CameraConfig()) is None  # the simulator's own recordings: driven


def test_drive_with_a_missing_checkpoint_or_no_routes_is_one_line_exit_2(tmp_path, capsys):
    from moedrive.cli.main import main

    missing = tmp_path / "experiment=geminus,seed=0" / "checkpoints" / "last.ckpt"
    for argv, message in (
        (["drive", "--ckpt", str(missing)], f"moedrive drive: error: --ckpt {missing}: no such file"),
        (["drive", "--policy", "expert", "--routes-per-type", "0"], "--routes-per-type must be >= 1, got 0"),
    ):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err, err


def test_sim_record_refuses_a_recording_without_a_validation_split(tmp_path, capsys):
    from moedrive.cli.sim import record_main

    out = tmp_path / "clips"
    assert record_main(["--out", str(out), "--routes-per-type", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert "--routes-per-type 1 with --val-routes-per-type 1 records no validation clip" in err
    assert "use --routes-per-type 2 or more, or --val-routes-per-type 0" in err
    assert not out.exists()


def test_plugins_list_pattern_matches_group_names_too(capsys):
    from moedrive.cli.plugins import main

    assert main(["list", "rout"]) == 0
    rows = [line.split() for line in capsys.readouterr().out.splitlines()[1:] if line.startswith("model/")]
    routers = {r[1] for r in rows}
    assert {r[0] for r in rows} == {"model/router"}
    assert {"single", "topk", "scenario_aware", "dual_aware", "random_routing"} <= routers
    assert main(["list", "model/experts"]) == 0
    assert {"gru", "lora"} <= {
        line.split()[1] for line in capsys.readouterr().out.splitlines()[1:] if line.strip()[:6] == "model/"
    }
    assert main(["list", "*aware"]) == 0  # a glob on names still works
    assert {line.split()[1] for line in capsys.readouterr().out.splitlines()[1:-2] if line.strip()} >= {
        "dual_aware",
        "scenario_aware",
    }
    assert main(["list", "no_such_thing"]) == 1
    assert capsys.readouterr().err.strip() == "moedrive plugins: no part or group matches 'no_such_thing'"


def test_the_frame_cache_hint_is_the_whole_data_index_command():
    from types import SimpleNamespace

    from moedrive.data.bench2drive.cache import index_command
    from moedrive.data.bench2drive.stored import ScanOptions

    sim = SimpleNamespace(
        options=ScanOptions(teacher=False, scenario_table="embedded"), meta={"root": "/d/my clips"}
    )
    assert index_command(sim, (64, 128), None) == (
        "moedrive data index '/d/my clips' --cache --image-size 64 128 --no-teacher --scenario-table embedded"
    )
    b2d = SimpleNamespace(options=ScanOptions(), meta={"root": "/data/b2d"})
    assert index_command(b2d, (256, 900), (0, 256, 0, 900)) == (
        "moedrive data index /data/b2d --cache --image-size 256 900 --crop 0 256 0 900"
    )


def test_a_run_error_from_a_tool_is_one_line_with_its_exit_status(monkeypatch, capsys):
    """A FileWriteError (a full disk during `moedrive demo`) ends in one line and the error's exit status."""
    from moedrive.cli import main as cli_main
    from moedrive.runs import FileWriteError, RunError

    def full_disk(argv: list[str]) -> int:
        raise FileWriteError(
            "could not write /runs/x/metrics.json: No space left on device", Path("/runs/x"), True
        )

    class Preempted(RunError):
        exit_code = 143

    def preempted(argv: list[str]) -> int:
        raise Preempted("preempted by SIGTERM; last.ckpt saved")

    monkeypatch.setitem(cli_main.TOOLS, "demo", full_disk)
    assert cli_main.main(["demo"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["moedrive: error: could not write /runs/x/metrics.json: No space left on device"]
    monkeypatch.setitem(cli_main.TOOLS, "demo", preempted)
    assert cli_main.main(["demo"]) == 143
    assert capsys.readouterr().err.strip() == "moedrive: error: preempted by SIGTERM; last.ckpt saved"

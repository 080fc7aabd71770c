"""Mistakes on the command line end in one line naming the key and value, exit status 2, no traceback (issues 8,
10, 18), run in this process (``moedrive.cli.main.main``) so that each case costs a config composition only."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from moedrive.cli.main import main
from moedrive.pipeline import runner
from moedrive.testing import QUIET, moedrive_in_process

TINY = [
    "data=synthetic",
    "data.dataset.num_samples={train:32,val:16,test:16}",
    "trainer.max_epochs=1",
    *QUIET,
]


@pytest.fixture
def moedrive(capsys, monkeypatch):
    """``moedrive ARGS`` in this process: ``(exit status, stderr lines)``; logging and sys.argv restored."""
    monkeypatch.delenv("HYDRA_FULL_ERROR", raising=False)
    monkeypatch.setattr(sys, "argv", [sys.argv[0]])
    root = logging.getLogger()

    def run(*args: str) -> tuple[int, list[str]]:
        handlers, level = list(root.handlers), root.level
        capsys.readouterr()
        try:
            status = main(list(args))
        finally:  # a Hydra job configures logging onto this test's captured streams: undo it
            for handler in set(root.handlers) - set(handlers):
                root.removeHandler(handler)
                handler.close()
            root.setLevel(level)
        err = capsys.readouterr().err
        assert "Traceback" not in err, err
        return status, [line for line in err.splitlines() if line.strip()]

    return run


def _the_error(status: int, lines: list[str]) -> str:
    assert status == 2, lines
    errors = [line for line in lines if line.startswith("moedrive: error: ")]
    assert len(errors) == 1 and errors[0] == lines[-1], lines
    return errors[0].removeprefix("moedrive: error: ")


CASES = [
    (["test", "data=synthetic"], "ckpt_path="),
    (["test", "ckpt_path=/no/such/last.ckpt"], "ckpt_path=/no/such/last.ckpt: no such file"),
    (["fit", "data=bench2drive", "data.dataset.root=???"], "data.dataset.root is not set"),
    (["fit", "data=bench2drive", "data.dataset.root=/no/such/root"], "data.dataset.root=/no/such/root"),
    (["fit", "data=synthetic", "trainer.max_epochs=abc"], "trainer.max_epochs='abc'"),
    (["fit", "data=synthetic", "trainer.max_epoch=3"], "Did you mean 'max_epochs'"),
    (["fit", "model/routr=dual_aware"], "Did you mean 'model/router'"),
    (["fit", "model/router=dual_awar"], "Did you mean 'dual_aware'"),
    (["fit", "data=synthetic", "data.dataset.num_samples.train=0"], "data.dataset.num_samples.train=0"),
    (["fit", "data=synthetic", "data.batch_size=-4"], "data.batch_size=-4"),
    # issue 18: every value checked where it enters
    (["fit", "optimizer.lr=nan"], "optimizer.lr=nan: must be a finite number"),
    (["fit", "optimizer.lr=-1"], "optimizer.lr=-1.0: must be > 0"),
    (["fit", "optimizer.lr=0"], "optimizer.lr=0.0: must be > 0"),
    (["fit", "optimizer.weight_decay=inf"], "optimizer.weight_decay=inf: must be a finite number"),
    (["fit", "seed=-1"], "seed=-1: must be an integer in [0, 4294967295]"),
    (["fit", "seed=4294967296"], "seed=4294967296: must be an integer in [0, 4294967295]"),
    (["fit", "trainer.gradient_clip_val=nan"], "trainer.gradient_clip_val=nan: must be a finite number"),
    (["fit", "trainer.gradient_clip_val=-1"], "trainer.gradient_clip_val=-1: must be >= 0"),
    (["fit", "trainer.devices=abc"], "trainer.devices='abc': expected a count > 0, -1 (all), 'auto'"),
    (["fit", "trainer.devices=0"], "trainer.devices=0: expected a count > 0"),
    (["fit", "data.dataset.noise=nan"], "data.dataset.noise=nan: must be a finite number in [0, 255]"),
    (["fit", "data.dataset.noise=1e6"], "data.dataset.noise=1000000.0: must be a finite number in [0, 255]"),
    (["fit", "loss.traj=nan"], "loss.traj=nan: must be a finite number"),
    (["fit", "trainer.limit_train_batches=-1"], "trainer.limit_train_batches=-1: must be a batch count >= 0"),
    (["fit", "trainer.limit_val_batches=1.5"], "trainer.limit_val_batches=1.5: must be a batch count >= 0"),
    (["fit", "+trainer.accumulate_grad_batches=0"], "trainer.accumulate_grad_batches=0: must be a positive"),
]


@pytest.mark.parametrize(("args", "expected"), CASES, ids=[" ".join(a) for a, _ in CASES])
def test_mistake_is_one_line_naming_the_key(args, expected, tmp_path, moedrive):
    message = _the_error(*moedrive(*args, f"hydra.run.dir={tmp_path}"))
    assert expected in message, message
    assert not any(tmp_path.iterdir())  # stopped before anything was written


def test_gpu_trainer_without_a_gpu_is_one_line(tmp_path, moedrive, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    message = _the_error(*moedrive("fit", "trainer=gpu", f"hydra.run.dir={tmp_path}"))
    assert message == (
        "trainer.accelerator=gpu: no CUDA GPU is available here (torch.cuda.is_available() is False); "
        "use trainer=cpu or trainer.accelerator=auto"
    )


def test_valid_devices_forms_pass():
    from moedrive.cli.checks import _devices_ok

    assert all(_devices_ok(v) for v in (1, 4, -1, "auto", "2", "-1", "0,1", "1,", [0, 1], None))
    assert not any(_devices_ok(v) for v in ("abc", 0, -2, "0", [], [-1], True, "1,a", 1.5))


# -- a user's config files ------------------------------------------------------------------------------------
def test_a_python_tag_in_a_user_config_is_refused_without_running_it(tmp_path, moedrive):
    configs = tmp_path / "configs"
    (configs / "experiment").mkdir(parents=True)
    sentinel = tmp_path / "ran"
    (configs / "mine.yaml").write_text("defaults:\n  - config\n  - _self_\nseed: 3\n")
    (configs / "experiment" / "evil.yaml").write_text(
        f'# @package _global_\nseed: 1\noptimizer:\n  lr: !!python/object/apply:os.system ["touch {sentinel}"]\n'
    )
    for flags in (
        ["-cd", str(configs), "-cn", "mine"],
        [f"--config-path={configs}", "--config-name", "mine"],
    ):
        message = _the_error(*moedrive("fit", *flags, f"hydra.run.dir={tmp_path / 'run'}"))
        assert message == (
            f"{configs / 'experiment' / 'evil.yaml'} line 4: YAML tag "
            "'tag:yaml.org,2002:python/object/apply:os.system' refused (configs are plain data; a Python tag "
            "could run code)"
        )
    assert not sentinel.exists() and not (tmp_path / "run").exists()


def test_a_python_tag_in_a_run_folders_config_is_one_line(tmp_path, moedrive):
    """The resume rule reads the folder's config.yaml: a tampered one is refused in one line, not a traceback."""
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "checkpoints" / "last.ckpt").write_bytes(b"x")
    (tmp_path / "config.yaml").write_text("seed: !!python/object/apply:os.getpid []\n")
    message = _the_error(*moedrive("fit", *TINY, f"hydra.run.dir={tmp_path}"))
    assert message.startswith(f"{tmp_path / 'config.yaml'} line 1: YAML tag 'tag:yaml.org,2002:python/object")


# -- a finished run's folder ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("finished")
    moedrive_in_process("fit", *TINY, f"hydra.run.dir={run}")
    return run


RECORDS = (".hydra/config.yaml", ".hydra/hydra.yaml", ".hydra/overrides.yaml", "config.yaml", "metrics.json")


def test_the_job_writes_hydras_record_of_the_run(finished_run):
    saved = OmegaConf.load(finished_run / ".hydra" / "config.yaml")
    assert saved.optimizer.lr == 3.0e-3 and saved.trainer.max_epochs == 1 and saved.command == "fit"
    assert "hydra" not in saved  # as Hydra writes it: the task config, its own node apart
    overrides = OmegaConf.load(finished_run / ".hydra" / "overrides.yaml")
    assert list(overrides) == ["++command=fit", *TINY]
    hydra_node = OmegaConf.load(finished_run / ".hydra" / "hydra.yaml").hydra
    assert hydra_node.output_subdir == ".hydra" and hydra_node.runtime.output_dir == str(finished_run)
    assert not list(finished_run.glob(".hydra/.*.tmp"))


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["fit", *TINY, "optimizer.lr=nan"], "optimizer.lr=nan: must be a finite number"),
        (["fit", *TINY, "optimizer.lr=0.5"], "holds a run with another config (optimizer.lr: 0.003 -> 0.5)"),
        (["fit", *TINY, "trainer.devices=abc"], "trainer.devices='abc'"),
    ],
    ids=["bad value", "another config", "bad devices"],
)
def test_a_refused_command_leaves_the_finished_runs_records_as_they_were(
    finished_run, moedrive, args, expected
):
    before = {name: (finished_run / name).read_bytes() for name in RECORDS}
    message = _the_error(*moedrive(*args, f"hydra.run.dir={finished_run}"))
    assert expected in message, message
    assert {name: (finished_run / name).read_bytes() for name in RECORDS} == before


@pytest.mark.parametrize(
    ("override", "expected"),
    [
        ("optimizer.lr=nan", "optimizer.lr=nan: must be a finite number"),
        ("trainer.gradient_clip_val=nan", "trainer.gradient_clip_val=nan: must be a finite number"),
        ("trainer.devices=abc", "trainer.devices='abc'"),
        ("data.dataset.noise=nan", "data.dataset.noise=nan: must be a finite number in [0, 255]"),
    ],
)
def test_bad_values_for_test_of_a_checkpoint_are_one_line(
    finished_run, moedrive, tmp_path, override, expected
):
    ckpt = finished_run / "checkpoints" / "last.ckpt"
    message = _the_error(*moedrive("test", f"ckpt_path={ckpt}", override, f"hydra.run.dir={tmp_path}"))
    assert expected in message, message
    assert not (tmp_path / "metrics.json").exists()


# -- a subprocess: the exit status the shell sees ----------------------------------------------------------------
def test_debug_shows_the_traceback_and_the_shell_sees_exit_status_2(tmp_path):
    """The one case run as a user runs it (``python -m moedrive.cli.main``: main's status through sys.exit)."""
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    result = subprocess.run(
        runner.command("fit", "data=synthetic", "trainer.max_epochs=abc", "--debug", f"hydra.run.dir={tmp_path}"),
        capture_output=True, text=True, env=env, timeout=300,
    )  # fmt: skip
    assert result.returncode == 2 and "Traceback" in result.stderr and "trainer.max_epochs" in result.stderr
    assert result.stderr.strip().splitlines()[-1].startswith("moedrive: error: trainer.max_epochs='abc'")


def test_hydra_help_and_info_without_argument_work():
    for flag, expected in (("--hydra-help", "Hydra"), ("--info", "Config search path")):
        result = moedrive_in_process("fit", flag, check=False)
        assert result.returncode == 0, result.stderr[-2000:]
        assert expected in result.stdout

"""What a user sees from the ``moedrive`` command: each line once, the app's own name, its version, completion."""

from __future__ import annotations

import importlib.metadata
import os
import shutil
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from moedrive.testing import run_moedrive

BIN = Path(sys.executable).parent


def _is_progress(line: str) -> bool:
    return (
        "\r" in line
        or "it/s]" in line
        or "s/it]" in line
        or line.startswith(("Epoch ", "Validation", "Sanity"))
    )


def test_no_output_line_of_a_fit_appears_twice(tmp_path):
    result = run_moedrive(
        "fit", "experiment=geminus", "data=synthetic", "data.dataset.num_samples={train:32,val:16,test:16}",
        "data.batch_size=16", "trainer.max_epochs=1", f"hydra.run.dir={tmp_path}",
    )  # fmt: skip
    lines = [
        line.strip()
        for line in (result.stdout + "\n" + result.stderr).split("\n")
        if line.strip() and not _is_progress(line)
    ]
    repeated = {line: n for line, n in Counter(lines).items() if n > 1}
    assert repeated == {}
    assert any("GPU available" in line for line in lines)  # Lightning's lines are shown, once
    assert sum("Total params" in line for line in lines) == 1  # the model summary once
    assert not any(
        "Tip:" in line or "DeprecationWarning" in line or "is deprecated" in line for line in lines
    )
    log = (tmp_path / "moedrive.log").read_text()  # the log file is named after the app and has them too
    assert log.count("GPU available") == 1


def test_version_and_help_name_moedrive():
    version = importlib.metadata.version("moedrive")
    assert run_moedrive("--version").stdout.strip() == f"moedrive {version}"
    help_text = run_moedrive("fit", "--help").stdout
    assert help_text.startswith("moedrive is powered by Hydra.")
    assert "hydra_app" not in help_text and "logger: csv, many, mlflow, none, tensorboard, wandb" in help_text


def _bash_env() -> dict[str, str]:
    env = {**os.environ, "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}"}
    env.pop("HYDRA_FULL_ERROR", None)
    return env


@pytest.fixture(scope="module")
def bash_completion_script() -> str:
    """What ``eval "$(moedrive -sc install=bash)"`` evaluates (the same for every line completed below)."""
    if shutil.which("bash") is None:
        pytest.skip("needs bash")
    if not (BIN / "moedrive").exists():
        pytest.skip("needs the installed moedrive console script")
    result = subprocess.run(
        ["bash", "-c", "moedrive -sc install=bash"],
        capture_output=True,
        text=True,
        env=_bash_env(),
        timeout=300,
    )
    assert result.returncode == 0 and "hydra_bash_completion" in result.stdout, result.stderr
    return result.stdout


@pytest.mark.parametrize(
    ("line", "word", "expected"),
    [
        ("moedrive f", 1, "fit"),
        ("moedrive fit model/router=dual", 2, "model/router=dual_aware"),
        ("moedrive fit experiment=geminus logger=tens", 3, "logger=tensorboard"),
        ("moedrive test model.router.ta", 2, "model.router.tau="),
    ],
)
def test_bash_completion_of_a_verb_first_command_line(bash_completion_script, line, word, expected):
    script = f'{bash_completion_script}\nCOMP_LINE="{line}" COMP_CWORD={word} hydra_bash_completion\n'
    script += 'printf "%s\\n" "${COMPREPLY[@]}"'
    result = subprocess.run(
        ["bash", "-c", script], capture_output=True, text=True, env=_bash_env(), timeout=300
    )
    assert expected in result.stdout.split("\n"), result.stdout + result.stderr


def test_slurm_job_names_and_the_log_file_are_named_moedrive():
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    from moedrive.cli.composition import compose
    from moedrive.cli.config_groups import register_parts_with_hydra

    register_parts_with_hydra()
    cfg = compose(["+launcher=slurm"])
    assert cfg.hydra.job.name == "moedrive" and cfg.hydra.launcher.name == "moedrive"
    filename = OmegaConf.to_container(cfg.hydra.job_logging.handlers.file)["filename"]  # unresolved
    assert filename == "${hydra.runtime.output_dir}/${hydra.job.name}.log"

"""Mistakes on the command line end in one line naming the key, exit status 2, no traceback (issue 8, 10)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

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
]


def _moedrive(*args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    return subprocess.run(
        [sys.executable, "-m", "moedrive.cli.main", *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )


@pytest.mark.parametrize(("args", "expected"), CASES, ids=[" ".join(a) for a, _ in CASES])
def test_mistake_is_one_line_naming_the_key(args, expected, tmp_path):
    result = _moedrive(*args, f"hydra.run.dir={tmp_path}")
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == 2, result.stderr[-3000:]
    assert "Traceback" not in result.stderr
    assert len(lines) <= 3, result.stderr
    assert lines[-1].startswith("moedrive: error: ") and expected in lines[-1], lines
    assert not (tmp_path / "checkpoints").exists()  # stopped before any work


def test_debug_shows_the_traceback(tmp_path):
    result = _moedrive(
        "fit", "data=synthetic", "trainer.max_epochs=abc", "--debug", f"hydra.run.dir={tmp_path}"
    )
    assert result.returncode == 2 and "Traceback" in result.stderr and "trainer.max_epochs" in result.stderr


def test_hydra_help_and_info_without_argument_work():
    for flag, expected in (("--hydra-help", "Hydra"), ("--info", "Config search path")):
        result = _moedrive("fit", flag)
        assert result.returncode == 0, result.stderr[-2000:]
        assert expected in result.stdout

"""The package's one subprocess runner: the command a user would type, with this interpreter and environment."""

from __future__ import annotations

import sys

import pytest

from moedrive.pipeline import runner, stages


def test_the_command_and_its_environment(monkeypatch):
    assert runner.command("fit", "-m") == [sys.executable, "-m", "moedrive.cli.main", "fit", "-m"]
    monkeypatch.setenv("OMP_NUM_THREADS", "7")
    env = runner.environment()
    assert env["PYTHONUNBUFFERED"] == "1" and env["OMP_NUM_THREADS"] == "7"
    assert runner.environment(threads=2, extra={"HYDRA_FULL_ERROR": "1"})["OMP_NUM_THREADS"] == "2"
    assert runner.environment(extra={"HYDRA_FULL_ERROR": "1"})["HYDRA_FULL_ERROR"] == "1"
    assert runner.shown("test", "x=1", threads=3) == "OMP_NUM_THREADS=3 moedrive test x=1"


def test_a_real_run_returns_the_exit_status_and_its_output():
    result = runner.run("no-such-verb", capture=True, timeout=120)
    assert result.returncode == 2 and "unknown command 'no-such-verb'" in result.stderr


def test_a_failed_step_ends_in_one_line_naming_the_command(capsys):
    with pytest.raises(SystemExit) as exc:
        stages.step("moedrive demo", "no-such-verb", "a=1")
    assert str(exc.value.code) == "moedrive demo: error: moedrive no-such-verb a=1 failed (exit 2)"
    assert "$ moedrive no-such-verb a=1" in capsys.readouterr().out

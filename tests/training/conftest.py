"""The uninterrupted baseline run shared by the reliability tests (helpers in fit_runs.py)."""

from __future__ import annotations

from typing import Any

import pytest
from fit_runs import fit_args, results

from moedrive.testing import run_moedrive


@pytest.fixture(scope="session")
def baseline(tmp_path_factory) -> dict[str, Any]:
    """The uninterrupted run's figures (and folder)."""
    run_dir = tmp_path_factory.mktemp("baseline") / "run"
    run_moedrive(*fit_args(run_dir))
    return {"dir": run_dir, "results": results(run_dir)}

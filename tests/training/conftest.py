"""The uninterrupted baseline run shared by the reliability tests (helpers in fit_runs.py): made once per pytest
run, whichever workers the modules that use it land on; it is read, never written (a test that writes into a
fit's folder copies it first)."""

from __future__ import annotations

from typing import Any

import pytest
from fit_runs import fit_args, results

from moedrive.testing import moedrive_in_process, once_per_run


@pytest.fixture(scope="session")
def baseline(tmp_path_factory) -> dict[str, Any]:
    """The uninterrupted run's figures (and folder)."""
    run_dir = (
        once_per_run(
            tmp_path_factory, "baseline", lambda folder: moedrive_in_process(*fit_args(folder / "run"))
        )
        / "run"
    )
    return {"dir": run_dir, "results": results(run_dir)}

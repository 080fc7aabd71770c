"""Shared fixtures of the embedded-simulator tests (a small recorded dataset, reused across modules)."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")


@pytest.fixture(scope="session")
def recorded_clips(tmp_path_factory):
    """Two expert clips (cut-in, speed limit) recorded once per session: (root, summary)."""
    from moedrive.sim.recorder import record_dataset

    root = tmp_path_factory.mktemp("sim_clips")
    summary = record_dataset(
        root, 1, seed=0, val_routes_per_type=0, types=("SimCutIn", "SimSpeedLimit"), progress=False
    )
    return root, summary

"""Fixtures shared by the test suite; reusable helpers live in moedrive.testing."""

from __future__ import annotations

import os

import pytest

from moedrive.testing import random_batch

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture
def tiny_batch():
    return random_batch()

"""The closed-loop process pool yields every result and leaves no worker behind, also when a task fails."""

from __future__ import annotations

import multiprocessing

import pytest

from moedrive.pipeline.pool import imap_spawned


def test_every_result_and_no_worker_left():
    assert sorted(imap_spawned(abs, [-3, 1, -2, 5], workers=2)) == [1, 2, 3, 5]
    assert not multiprocessing.active_children()


def test_a_failing_task_raises_and_ends_the_workers():
    with pytest.raises(TypeError):
        list(imap_spawned(abs, [1, "x", 3], workers=2))
    assert not multiprocessing.active_children()

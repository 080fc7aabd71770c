"""The one world <-> ego transform shared by the data reader, the embedded simulator and the CARLA agent."""

from __future__ import annotations

import math

import numpy as np
import pytest

from moedrive import geometry


def test_every_path_uses_the_one_transform() -> None:
    from moedrive.agents import bench2drive_agent
    from moedrive.data.bench2drive import samples
    from moedrive.sim import closed_loop, conventions, expert

    for module in (samples, conventions, closed_loop, expert, bench2drive_agent):
        assert module.world_to_ego is geometry.world_to_ego, module.__name__
    assert conventions.ego_to_world is geometry.ego_to_world


@pytest.mark.parametrize(
    ("theta", "ahead", "right"),
    [
        (0.0, (0.0, -5.0), (3.0, 0.0)),  # north: ahead is world -y, right is east
        (math.pi / 2, (5.0, 0.0), (0.0, 3.0)),  # east: right is south (+y)
        (math.pi, (0.0, 5.0), (-3.0, 0.0)),
        (-math.pi / 2, (-5.0, 0.0), (0.0, -3.0)),
    ],
)
def test_cardinal_headings(theta, ahead, right) -> None:
    ego = np.array([10.0, -20.0])
    np.testing.assert_allclose(geometry.world_to_ego(ego + ahead, ego, theta), [5.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(geometry.world_to_ego(ego + right, ego, theta), [0.0, 3.0], atol=1e-12)


def test_the_spec_matrix_inverse_and_broadcasting() -> None:
    rng = np.random.default_rng(0)
    theta = rng.uniform(-math.pi, math.pi, 5)
    ego = rng.normal(0, 50, (5, 2))
    points = rng.normal(0, 50, (5, 4, 2))
    local = geometry.world_to_ego(points, ego[:, None, :], theta[:, None])  # per-sample headings
    assert local.shape == (5, 4, 2)
    for i in range(5):
        phi = theta[i] - math.pi / 2
        rotation = np.array([[math.cos(phi), math.sin(phi)], [-math.sin(phi), math.cos(phi)]])
        np.testing.assert_allclose(local[i], (points[i] - ego[i]) @ rotation.T, atol=1e-9)
        np.testing.assert_allclose(geometry.ego_to_world(local[i], ego[i], theta[i]), points[i], atol=1e-9)
    np.testing.assert_allclose(
        geometry.ego_to_world(local, ego[:, None, :], theta[:, None]), points, atol=1e-9
    )

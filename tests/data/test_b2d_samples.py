"""GEMINUS' sample rules on hand-computed cases: ego transform, command one-hot, frame ranges, NaN heading."""

from __future__ import annotations

import math

import numpy as np
import pytest

from moedrive.data.bench2drive.errors import BadValueError, InvalidCommandError, NanHeadingError
from moedrive.data.bench2drive.samples import (
    ClipTrack,
    build_samples,
    clip_length,
    command_index,
    command_one_hot,
    sample_frames,
    world_to_ego,
)

EGO = np.array([10.0, 20.0])


@pytest.mark.parametrize(
    ("theta", "ahead", "to_the_right"),
    [
        (0.0, (10.0, 15.0), (13.0, 20.0)),  # north = world -y; east (+x) is to the right
        (math.pi / 2, (15.0, 20.0), (10.0, 23.0)),  # east; south (+y) is to the right
        (math.pi, (10.0, 25.0), (7.0, 20.0)),  # south; west is to the right
        (-math.pi / 2, (5.0, 20.0), (10.0, 17.0)),  # west; north is to the right
        (3 * math.pi / 2, (5.0, 20.0), (10.0, 17.0)),  # west again, other branch of the angle
    ],
)
def test_world_to_ego_cardinal_headings(theta, ahead, to_the_right):
    # 5 m straight ahead -> (5, 0); 3 m to the right -> (0, 3)
    np.testing.assert_allclose(world_to_ego(np.array(ahead) * 1.0, EGO, theta), [5.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(world_to_ego(np.array(to_the_right) * 1.0, EGO, theta), [0.0, 3.0], atol=1e-12)


def test_world_to_ego_matches_spec_matrix_at_arbitrary_heading():
    theta, point = 0.7, np.array([13.5, 17.25])
    phi = theta - math.pi / 2
    rotation = np.array([[math.cos(phi), math.sin(phi)], [-math.sin(phi), math.cos(phi)]])
    np.testing.assert_allclose(world_to_ego(point, EGO, theta), rotation @ (point - EGO), atol=1e-12)
    # heading 45 deg (north-east): a point 1 m north and 1 m east is sqrt(2) ahead
    np.testing.assert_allclose(
        world_to_ego(EGO + [1.0, -1.0], EGO, math.pi / 4), [math.sqrt(2), 0.0], atol=1e-12
    )


@pytest.mark.parametrize(
    ("raw", "index"), [(-1, 3), (1, 0), (2, 1), (3, 2), (4, 3), (5, 4), (6, 5), (4.0, 3), (-1.0, 3)]
)
def test_command_index_maps_void_to_lanefollow(raw, index):
    assert command_index(raw) == index
    assert command_one_hot(index).tolist() == [1.0 if k == index else 0.0 for k in range(6)]


@pytest.mark.parametrize("raw", [0, 7, -2, 2.5, True, None, "4"])
def test_command_index_rejects_non_road_options(raw):
    with pytest.raises(ValueError, match="next_command"):
        command_index(raw)


@pytest.mark.parametrize(
    ("n_annotations", "frames"),
    [
        (21, range(0)),
        (22, range(0)),
        (26, range(0)),
        (27, range(0, 1)),
        (40, range(0, 14)),
        (300, range(0, 274)),
    ],
)
def test_sample_frame_ranges(n_annotations, frames):
    # length = files - 1; < 21 skipped; samples are [0, length - 25)
    assert sample_frames(clip_length(n_annotations)) == frames


def _track(n_samples: int = 3, theta: float = 0.0) -> ClipTrack:
    """Ego heading north at 1 m per frame (x = 0, y = -frame)."""
    frames = np.arange(n_samples + 20, dtype=np.float64)
    return ClipTrack(
        x=np.zeros_like(frames),
        y=-frames,
        theta=np.full(n_samples, theta),
        speed=np.full(n_samples, 10.0),
        x_target=np.full(n_samples, 4.0),
        y_target=np.full(n_samples, -50.0),
        command=[-1] * n_samples,
    )


def test_build_samples_waypoints_targets_and_commands():
    samples = build_samples("Clip", _track())
    assert samples.frames.tolist() == [0, 1, 2]
    np.testing.assert_allclose(samples.waypoints[0], [[5, 0], [10, 0], [15, 0], [20, 0]], atol=1e-6)
    np.testing.assert_allclose(samples.waypoints[2], [[5, 0], [10, 0], [15, 0], [20, 0]], atol=1e-6)
    np.testing.assert_allclose(samples.target_point[0], [50.0, 4.0], atol=1e-6)  # target 50 m north, 4 m east
    np.testing.assert_allclose(samples.target_point[2], [48.0, 4.0], atol=1e-6)
    assert samples.command.tolist() == [3, 3, 3]
    assert samples.waypoints.dtype == np.float32 and samples.command.dtype == np.int8


def test_nan_heading_skip_names_the_frame_and_zero_follows_geminus():
    track = _track(theta=math.pi / 2)  # claims east while driving north: waypoints come out to the left
    track.theta[1] = float("nan")
    with pytest.raises(NanHeadingError, match=r"anno/00001\.json\.gz.*theta"):
        build_samples("Clip", track, nan_heading="skip")
    samples = build_samples("Clip", track, nan_heading="zero")
    assert samples.zeroed_heading_frames == [1]
    np.testing.assert_allclose(samples.waypoints[1, 0], [5.0, 0.0], atol=1e-6)  # theta 0 = north: forward
    np.testing.assert_allclose(
        samples.waypoints[0, 0], [0.0, -5.0], atol=1e-6
    )  # theta east: the northward path is left


def test_non_finite_values_and_bad_commands_are_named():
    track = _track()
    track.y[22] = float("inf")  # a future waypoint frame
    with pytest.raises(BadValueError, match=r"anno/00022\.json\.gz.*'y'"):
        build_samples("Clip", track)
    track = _track()
    track.command[2] = 0
    with pytest.raises(InvalidCommandError, match=r"anno/00002\.json\.gz.*next_command.*value 0"):
        build_samples("Clip", track)

"""The ego's planned route: a dense reference polyline with lane-change offsets, commands and speed limits.

A route is built from a chain of highway-env lanes (its *base* polyline, 1 m spacing, extended past the goal so
that look-ahead points stay defined). Lane changes the route asks for (ramp -> main road, around a blocker) are
lateral offset zones on the base: the *path* is ``base + offset(s) * right_normal``. Everything measured along
the route uses the base arc length ``s``: progress, route completion, the ~25 m target point, the command.
"""

from __future__ import annotations

import bisect
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from moedrive.sim.conventions import CHANGELANELEFT, CHANGELANERIGHT, LANEFOLLOW, right_normal

LaneIndex = tuple[str, str, int]

TARGET_POINT_DISTANCE = 25.0
"""Metres ahead of the ego (along the route) of the target point on straight roads (the Bench2Drive spec's ~25 m)."""
TARGET_POINT_MIN_DISTANCE = 8.0
TARGET_CHORD_TOLERANCE = 1.0
"""In curves the target point comes closer, so the chord to it stays within this many metres of the route (see
:meth:`Route.target_point`)."""
COMMAND_LOOKAHEAD = 15.0
"""A turn command is announced this many metres before the junction lane that carries it."""


@dataclass(frozen=True)
class OffsetZone:
    """The route moves laterally from ``offset_from`` to ``offset_to`` (metres, positive = right of the base)
    between base arc lengths ``s_start`` and ``s_end`` (a smooth cosine blend)."""

    s_start: float
    s_end: float
    offset_from: float
    offset_to: float


STOP_SPEED = 0.3
"""m/s: at a stop sign's line (kind ``"stop"``) the ego must stand, slower than this, with its front bumper within
:data:`STOP_ZONE` metres before the line; crossing the line without it is a ``stop_infraction``."""
STOP_ZONE = 6.0


@dataclass(frozen=True)
class StopLine:
    """A line across the route at base arc length ``s``: a traffic light's stop line, a yield line, or a stop
    sign's line (a full stop first -- see :data:`STOP_SPEED` -- then give way as at a yield line)."""

    s: float
    kind: str  # "light" | "yield" | "stop"
    light: object | None = None  # moedrive.sim.world.TrafficLight for kind == "light"
    conflict_end_s: float | None = None  # for "yield" / "stop": where the conflict area ends along the route
    others_min_speed: float = 0.0
    """For "yield" / "stop": the give-way check predicts other vehicles at least this fast (m/s): a car with the
    right of way that stands at the junction may go at any moment (0: constant speed, as measured)."""


@dataclass
class Route:
    base: np.ndarray  # [N, 2] world points, 1 m apart
    s: np.ndarray  # [N] arc length of each base point
    speed_limits: np.ndarray  # [N] m/s
    turn_commands: (
        np.ndarray
    )  # [N] RoadOption tag of the lane each point belongs to (LANEFOLLOW off junctions)
    goal_s: float
    start_s: float = 0.0
    offset_zones: tuple[OffsetZone, ...] = ()
    stop_lines: tuple[StopLine, ...] = ()
    roads: frozenset[tuple[str, str]] = field(
        default_factory=frozenset
    )  # (from, to) edges the route drives on
    offsets: np.ndarray = field(init=False)
    path: np.ndarray = field(init=False)
    directions: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        segments = np.diff(self.base, axis=0)
        lengths = np.linalg.norm(segments, axis=1)
        directions = segments / np.maximum(lengths, 1e-9)[:, None]
        self.directions = np.vstack([directions, directions[-1:]])
        self.offsets = np.array([self.offset_at(s) for s in self.s])
        self.path = self.base + self.offsets[:, None] * right_normal(self.directions)
        self._s_list = self.s.tolist()

    # --- geometry -------------------------------------------------------------------------------------------
    @property
    def length(self) -> float:
        """Driving distance from the start to the goal (m): the denominator of route completion."""
        return float(self.goal_s - self.start_s)

    def offset_at(self, s: float) -> float:
        offset = self.offset_zones[0].offset_from if self.offset_zones else 0.0
        for zone in self.offset_zones:
            if s <= zone.s_start:
                break
            if s >= zone.s_end:
                offset = zone.offset_to
                continue
            blend = 0.5 - 0.5 * np.cos(np.pi * (s - zone.s_start) / (zone.s_end - zone.s_start))
            offset = zone.offset_from + (zone.offset_to - zone.offset_from) * blend
            break
        return float(offset)

    def _index(self, s: float) -> tuple[int, float]:
        grid = self._s_list
        s = min(max(float(s), grid[0]), grid[-1])
        i = min(max(bisect.bisect_right(grid, s) - 1, 0), len(grid) - 2)
        t = (s - grid[i]) / max(grid[i + 1] - grid[i], 1e-9)
        return i, t

    def base_point(self, s: float) -> np.ndarray:
        i, t = self._index(s)
        return self.base[i] + t * (self.base[i + 1] - self.base[i])

    def path_point(self, s: float) -> np.ndarray:
        i, t = self._index(s)
        return self.path[i] + t * (self.path[i + 1] - self.path[i])

    def directions_at(self, s: np.ndarray) -> np.ndarray:
        """Unit directions ``[N, 2]`` of the base at arc lengths ``s [N]`` (vectorised :meth:`direction_at`)."""
        i = np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, len(self.s) - 2)
        return self.directions[i]

    def direction_at(self, s: float) -> np.ndarray:
        i, _ = self._index(s)
        return self.directions[i]

    def heading_at(self, s: float) -> float:
        d = self.direction_at(s)
        return float(np.arctan2(d[1], d[0]))

    def speed_limit_at(self, s: float) -> float:
        i, _ = self._index(s)
        return float(self.speed_limits[i])

    def point_with_offset(self, s: float, offset: float) -> np.ndarray:
        """World point at base arc length ``s`` and lateral ``offset`` (m, right positive) from the base."""
        return self.base_point(s) + offset * right_normal(self.direction_at(s))

    def project(
        self, position: np.ndarray, hint_s: float | None = None, window: float = 40.0
    ) -> tuple[float, float]:
        """(s, lateral offset from the base, right positive) of a world position.

        With ``hint_s`` only base segments within ``[hint_s - window/2, hint_s + window]`` are searched, so a route
        that passes near itself (a roundabout) cannot make the ego's progress jump.
        """
        p = np.asarray(position, dtype=np.float64)
        lo, hi = 0, len(self.s) - 1
        if hint_s is not None:
            lo = max(0, int(np.searchsorted(self.s, hint_s - window / 2)) - 1)
            hi = min(len(self.s) - 1, int(np.searchsorted(self.s, hint_s + window)) + 1)
        a, b = self.base[lo:hi], self.base[lo + 1 : hi + 1]
        ab = b - a
        lengths2 = np.maximum((ab**2).sum(axis=1), 1e-12)
        t = np.clip(((p - a) * ab).sum(axis=1) / lengths2, 0.0, 1.0)
        closest = a + t[:, None] * ab
        distances = np.linalg.norm(p - closest, axis=1)
        k = int(np.argmin(distances))
        s = float(self.s[lo + k] + t[k] * np.sqrt(lengths2[k]))
        lateral = float((p - closest[k]) @ right_normal(self.directions[lo + k]))
        return s, lateral

    def project_many(
        self, points: np.ndarray, s_lo: float, s_hi: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Vectorised :meth:`project` of ``points [P, 2]`` onto the base between ``s_lo`` and ``s_hi``:
        (s [P], lateral [P], distance to the base [P])."""
        lo = max(0, int(np.searchsorted(self.s, s_lo)) - 1)
        hi = min(len(self.s) - 1, int(np.searchsorted(self.s, s_hi)) + 1)
        a, ab = self.base[lo:hi], self.base[lo + 1 : hi + 1] - self.base[lo:hi]
        lengths2 = np.maximum((ab**2).sum(axis=1), 1e-12)
        rel = np.asarray(points, dtype=np.float64)[:, None, :] - a[None]  # [P, S, 2]
        t = np.clip((rel * ab[None]).sum(axis=2) / lengths2[None], 0.0, 1.0)
        offset = rel - t[..., None] * ab[None]
        distance = np.linalg.norm(offset, axis=2)
        k = np.argmin(distance, axis=1)
        rows = np.arange(len(k))
        s = self.s[lo + k] + t[rows, k] * np.sqrt(lengths2[k])
        normals = right_normal(self.directions[lo + k])
        lateral = (offset[rows, k] * normals).sum(axis=1)
        return s, lateral, distance[rows, k]

    # --- navigation -----------------------------------------------------------------------------------------
    def target_distance(self, s: float, position: np.ndarray | None = None) -> float:
        """How far ahead (m, along the route) the target point lies: :data:`TARGET_POINT_DISTANCE`, or less, down to
        :data:`TARGET_POINT_MIN_DISTANCE`, where the straight line from the ego (``position``; the route point at
        ``s`` if not given) to the point would leave the route path by more than :data:`TARGET_CHORD_TOLERANCE`.

        Why: TCP's PID steers at the target point whenever that asks for less steering than the predicted
        waypoints, i.e. it follows the line to the target. With a fixed 25 m target that line cuts a 24 m-radius
        roundabout by ~3 m, and a car that has to change lanes from standstill (behind a blocker, at the end of a
        merge lane) can only drift sideways over 25 m. A target whose line stays on the route keeps the shortcut
        inside the lane and lets a lane change be as sharp as the predicted waypoints ask.
        """
        i0 = int(np.searchsorted(self.s, s))
        points = self.path[i0 : i0 + int(TARGET_POINT_DISTANCE) + 2]
        if len(points) < 3:
            return TARGET_POINT_DISTANCE
        start = self.path_point(s) if position is None else np.asarray(position, dtype=np.float64)
        rel = points - start
        offsets = self.s[i0 : i0 + len(points)] - s
        for distance in np.arange(TARGET_POINT_DISTANCE, TARGET_POINT_MIN_DISTANCE - 1e-9, -1.0):
            chord = self.path_point(s + distance) - start
            length = float(np.linalg.norm(chord))
            if length < 1e-6:
                continue
            inside = offsets < distance
            deviation = np.abs(rel[inside, 0] * chord[1] - rel[inside, 1] * chord[0]) / length
            if deviation.size == 0 or float(deviation.max()) <= TARGET_CHORD_TOLERANCE:
                return float(distance)
        return TARGET_POINT_MIN_DISTANCE

    def target_point(self, s: float, position: np.ndarray | None = None) -> np.ndarray:
        """World point the policy is told to head for (the Bench2Drive target point): on the route path,
        :meth:`target_distance` metres ahead of arc length ``s`` (for an ego at ``position``)."""
        return self.path_point(s + self.target_distance(s, position))

    def command(self, s: float, lateral: float) -> int:
        """CARLA RoadOption for an ego at arc length ``s`` and lateral offset ``lateral`` from the base.

        A lane change is asked for while the route at the target point lies a lane away from the ego's lateral
        position (LEFT = negative offset); otherwise the next junction tag within :data:`COMMAND_LOOKAHEAD`
        (LEFT / RIGHT / STRAIGHT), otherwise LANEFOLLOW.
        """
        lane_shift = self.offset_at(s + TARGET_POINT_DISTANCE) - lateral
        if lane_shift < -2.0:
            return CHANGELANELEFT
        if lane_shift > 2.0:
            return CHANGELANERIGHT
        lo = int(np.searchsorted(self.s, s))
        hi = int(np.searchsorted(self.s, s + COMMAND_LOOKAHEAD, side="right"))
        for tag in self.turn_commands[lo:hi]:
            if tag != LANEFOLLOW:
                return int(tag)
        return LANEFOLLOW

    def completion(self, s: float) -> float:
        """Route completion in percent for a progress ``s``."""
        return float(np.clip(100.0 * (s - self.start_s) / max(self.length, 1e-9), 0.0, 100.0))


def build_route(
    network,
    lanes: Sequence[LaneIndex],
    *,
    start_s: float,
    goal_s: float,
    turn_commands: Sequence[int] | None = None,
    offset_zones: Sequence[OffsetZone] = (),
    stop_lines: Sequence[StopLine] = (),
    extension: float = 45.0,
    spacing: float = 1.0,
    smooth: int = 1,
) -> Route:
    """Sample a chain of lanes of ``network`` (a highway-env RoadNetwork) into a :class:`Route`.

    ``start_s`` and ``goal_s`` are arc lengths along the whole chain; ``turn_commands`` gives one RoadOption per
    lane (default LANEFOLLOW). The polyline continues straight for ``extension`` metres after the last lane.
    """
    tags = list(turn_commands) if turn_commands is not None else [LANEFOLLOW] * len(lanes)
    points: list[np.ndarray] = []
    limits: list[float] = []
    commands: list[int] = []
    for lane_index, tag in zip(lanes, tags, strict=True):
        lane = network.get_lane(lane_index)
        n = max(2, int(np.ceil(lane.length / spacing)) + 1)
        longitudinal = np.linspace(0.0, lane.length, n)
        sampled = np.array([lane.position(x, 0.0) for x in longitudinal])
        if points:
            sampled = sampled[1:]
        points.extend(sampled)
        limits.extend([float(lane.speed_limit)] * len(sampled))
        commands.extend([int(tag)] * len(sampled))
    base = np.array(points)
    if smooth > 1:
        pad = smooth // 2
        padded = np.vstack([np.repeat(base[:1], pad, axis=0), base, np.repeat(base[-1:], pad, axis=0)])
        kernel = np.ones(2 * pad + 1) / (2 * pad + 1)
        base = np.stack([np.convolve(padded[:, i], kernel, mode="valid") for i in range(2)], axis=1)
    direction = base[-1] - base[-2]
    direction = direction / np.linalg.norm(direction)
    n_extra = int(np.ceil(extension / spacing))
    extra = base[-1] + direction * spacing * np.arange(1, n_extra + 1)[:, None]
    base = np.vstack([base, extra])
    limits.extend([limits[-1]] * n_extra)
    commands.extend([LANEFOLLOW] * n_extra)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(base, axis=0), axis=1))])
    return Route(
        base=base,
        s=s,
        speed_limits=np.array(limits),
        turn_commands=np.array(commands, dtype=np.int64),
        goal_s=float(goal_s),
        start_s=float(start_s),
        offset_zones=tuple(offset_zones),
        stop_lines=tuple(stop_lines),
        roads=frozenset((f, t) for f, t, _ in lanes),
    )


def lane_chain_length(network, lanes: Sequence[LaneIndex]) -> list[float]:
    """Cumulative arc length at the start of each lane of a chain (and the total as the last entry)."""
    out = [0.0]
    for lane_index in lanes:
        out.append(out[-1] + float(network.get_lane(lane_index).length))
    return out

"""The route planner of TCP's CARLA agent: the next target point and navigation command along the global plan.

Behaviour (TCP / Bench2DriveZoo ``team_code/planner.py``, ``RoutePlanner(4.0, 50.0)``): the route is a queue of
``(position, command)`` points (the leaderboard's downsampled global plan, positions in the same world frame as the
ego position). Each step walks the queue from the second point while the route length walked so far is at most
``max_distance``; among those points, the farthest one still within ``min_distance`` of the ego is the last one
reached, and every point before it is dropped (the queue always keeps at least two points). The target is then the
queue's second point: the first route point that has not been reached yet.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Sequence

import numpy as np


def command_value(command: object) -> int:
    """A CARLA ``RoadOption`` (an enum with ``.value``) or a plain int -> the int (-1, 1..6)."""
    return int(getattr(command, "value", command))  # type: ignore[call-overload]


class RoutePlanner:
    """``run_step(ego_xy)`` -> ``(target_xy, command)`` along a route; stateful (points are consumed)."""

    def __init__(self, min_distance: float = 4.0, max_distance: float = 50.0) -> None:
        if not 0 < min_distance < max_distance:
            raise ValueError(f"need 0 < min_distance < max_distance, got {min_distance}, {max_distance}")
        self.min_distance = float(min_distance)
        self.max_distance = float(max_distance)
        self.route: deque[tuple[np.ndarray, int]] = deque()

    def set_route(self, route: Iterable[tuple[Sequence[float], object]]) -> None:
        """Replace the route by ``(position, command)`` pairs (position ``(x, y)``; command RoadOption or int)."""
        self.route.clear()
        for position, command in route:
            self.route.append((np.asarray(position, dtype=np.float64)[:2], command_value(command)))
        if not self.route:
            raise ValueError("the route planner needs a non-empty route")

    def run_step(self, ego_xy: Sequence[float]) -> tuple[np.ndarray, int]:
        """Advance past the points reached from ``ego_xy`` and return the next target point and its command."""
        if not self.route:
            raise RuntimeError("route planner has no route: call set_route first")
        if len(self.route) == 1:
            return self.route[0]
        ego = np.asarray(ego_xy, dtype=np.float64)[:2]
        reached = 0
        farthest = -np.inf
        walked = 0.0
        for i in range(1, len(self.route)):
            if walked > self.max_distance:
                break
            walked += float(np.linalg.norm(self.route[i][0] - self.route[i - 1][0]))
            distance = float(np.linalg.norm(self.route[i][0] - ego))
            if distance <= self.min_distance and distance > farthest:
                farthest = distance
                reached = i
        for _ in range(reached):
            if len(self.route) > 2:
                self.route.popleft()
        return self.route[1]

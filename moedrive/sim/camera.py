"""An ego-centred, ego-aligned top-down camera rendered with highway-env's pygame drawing.

The world is drawn (offscreen) on a highway-env ``WorldSurface`` around the view: road surfaces and lane lines
(pre-computed polygons per lane), world objects (lights, signs, obstacles draw themselves), then vehicles with
highway-env's ``VehicleGraphics``. The image is then resampled in numpy into the ego frame: the ego sits at
``ego_column`` of the width, mid-height, facing **right** (image columns = forward, image rows = the ego's
right). Rendering at ``supersample`` times the output resolution and averaging gives anti-aliased frames.

Default 64 x 128 at 0.6 m/px: 19 m behind, 58 m ahead, 19 m either side (wide enough to see crossing traffic
about 2 s before it reaches an intersection), small enough for a CPU-trained CNN.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

import pygame  # noqa: E402
from highway_env.road.graphics import RoadObjectGraphics, WorldSurface  # noqa: E402
from highway_env.road.lane import LineType, StraightLane  # noqa: E402
from highway_env.vehicle.graphics import VehicleGraphics  # noqa: E402


@dataclass(frozen=True)
class CameraConfig:
    height: int = 64
    width: int = 128
    meters_per_pixel: float = 0.6
    ego_column: float = 0.25  # the ego's position as a fraction of the width (it faces right)
    supersample: int = 2
    background: tuple[int, int, int] = (38, 66, 38)
    road_color: tuple[int, int, int] = (105, 105, 105)
    line_color: tuple[int, int, int] = (250, 250, 250)

    @property
    def ego_pixel(self) -> tuple[float, float]:
        """(column, row) of the ego centre in the output image."""
        return self.ego_column * self.width, self.height / 2.0

    def ego_to_pixel(self, points: np.ndarray) -> np.ndarray:
        """Ego-frame (forward, right) metres -> (column, row) pixels of the output image."""
        points = np.asarray(points, dtype=np.float64)
        u0, v0 = self.ego_pixel
        return np.stack(
            [u0 + points[..., 0] / self.meters_per_pixel, v0 + points[..., 1] / self.meters_per_pixel], -1
        )


class _LaneGeometry:
    """World-space road polygons and lane-line segments of one road network, computed once."""

    STRIPE_SPACING, STRIPE_LENGTH = 4.33, 3.0

    def __init__(self, network) -> None:
        self.polygons: list[tuple[np.ndarray, np.ndarray]] = []  # (points [M,2], bbox [4])
        segments: list[np.ndarray] = []
        for lanes in (to for to_dict in network.graph.values() for to in to_dict.values()):
            for lane in lanes:
                step = lane.length if isinstance(lane, StraightLane) and type(lane) is StraightLane else 1.5
                n = max(2, int(math.ceil(lane.length / step)) + 1)
                s = np.linspace(0.0, lane.length, n)
                half = lane.width_at(0.0) / 2.0
                left = np.array([lane.position(x, -half) for x in s])
                right = np.array([lane.position(x, half) for x in s])
                polygon = np.vstack([left, right[::-1]])
                self.polygons.append((polygon, np.r_[polygon.min(0), polygon.max(0)]))
                for side, edge in ((0, -half), (1, half)):
                    kind = lane.line_types[side]
                    if kind in (LineType.CONTINUOUS, LineType.CONTINUOUS_LINE):
                        pts = left if side == 0 else right
                        segments.append(np.stack([pts[:-1], pts[1:]], axis=1))
                    elif kind == LineType.STRIPED:
                        starts = np.arange(0.0, lane.length, self.STRIPE_SPACING)
                        ends = np.minimum(starts + self.STRIPE_LENGTH, lane.length)
                        a = np.array([lane.position(x, edge) for x in starts])
                        b = np.array([lane.position(x, edge) for x in ends])
                        segments.append(np.stack([a, b], axis=1))
        self.segments = np.concatenate(segments) if segments else np.zeros((0, 2, 2))


class TopDownCamera:
    """Renders :class:`CameraConfig` images of a :class:`~moedrive.sim.scenarios.base.SimEnv`."""

    def __init__(self, config: CameraConfig | None = None) -> None:
        self.config = config or CameraConfig()
        c = self.config
        pygame.display.init()
        self.scaling = c.supersample / c.meters_per_pixel  # surface pixels per metre
        half_w, half_h = c.width * c.meters_per_pixel / 2.0, c.height * c.meters_per_pixel / 2.0
        self.view_radius = math.hypot(half_w, half_h) + 1.0  # metres around the view centre
        size = int(math.ceil(2.0 * self.view_radius * self.scaling))
        self.surface = WorldSurface((size, size), 0, pygame.Surface((size, size)))
        self.surface.scaling = self.scaling
        self.surface.centering_position = [0.5, 0.5]
        # Sub-pixel sample grid in the ego frame (metres): forward along columns, right along rows.
        ss = c.supersample
        u0, v0 = c.ego_pixel
        cols = (np.arange(c.width * ss) + 0.5) / ss
        rows = (np.arange(c.height * ss) + 0.5) / ss
        forward, right = np.meshgrid((cols - u0) * c.meters_per_pixel, (rows - v0) * c.meters_per_pixel)
        self._grid_forward = forward.astype(np.float32).ravel()  # metres, row-major over [H*ss, W*ss]
        self._grid_right = right.astype(np.float32).ravel()
        self._view_forward = (c.width / 2.0 - u0) * c.meters_per_pixel
        self._geometry: tuple[object, _LaneGeometry] | None = None

    def _lanes(self, network) -> _LaneGeometry:
        if self._geometry is None or self._geometry[0] is not network:
            self._geometry = (network, _LaneGeometry(network))
        return self._geometry[1]

    def render(self, env) -> np.ndarray:
        """The camera image ``[H, W, 3]`` uint8 of ``env``'s ego."""
        c = self.config
        ego = env.vehicle
        direction = np.array([math.cos(ego.heading), math.sin(ego.heading)])
        right = np.array([-direction[1], direction[0]])
        centre = ego.position + self._view_forward * direction
        surface = self.surface
        surface.move_display_window_to(centre)
        self._draw_world(env, centre)

        # Surface pixel of every sub-pixel sample: an affine map of the precomputed ego-frame grid.
        base = (ego.position - np.asarray(surface.origin, dtype=np.float64)) * self.scaling
        dx, dy = direction * self.scaling
        rx, ry = right * self.scaling
        size = surface.get_width()
        px = np.clip(
            (self._grid_forward * dx + self._grid_right * rx + base[0]).astype(np.int32), 0, size - 1
        )
        py = np.clip(
            (self._grid_forward * dy + self._grid_right * ry + base[1]).astype(np.int32), 0, size - 1
        )
        packed = pygame.surfarray.pixels2d(surface)
        sampled = packed[px, py]
        del packed  # unlock the surface
        ss = c.supersample
        rgb = np.empty((c.height * ss, c.width * ss, 3), dtype=np.uint16)
        shifts = surface.get_shifts()
        for channel in range(3):
            rgb[..., channel] = ((sampled >> shifts[channel]) & 0xFF).reshape(c.height * ss, c.width * ss)
        # Average each ss x ss block (anti-aliasing).
        rows = sum(rgb[k::ss] for k in range(ss))
        block = sum(rows[:, k::ss] for k in range(ss))
        return ((block + (ss * ss) // 2) // (ss * ss)).astype(np.uint8)

    def _draw_world(self, env, centre: np.ndarray) -> None:
        c = self.config
        surface = self.surface
        surface.fill(c.background)
        lanes = self._lanes(env.road.network)
        lo, hi = centre - self.view_radius, centre + self.view_radius
        origin, scale = np.asarray(surface.origin, dtype=np.float64), self.scaling
        for polygon, bbox in lanes.polygons:
            if bbox[2] < lo[0] or bbox[0] > hi[0] or bbox[3] < lo[1] or bbox[1] > hi[1]:
                continue
            pygame.draw.polygon(surface, c.road_color, ((polygon - origin) * scale).astype(int).tolist())
        seg = lanes.segments
        if len(seg):
            visible = (seg.max(axis=1) >= lo).all(axis=1) & (seg.min(axis=1) <= hi).all(axis=1)
            width = max(1, int(round(0.3 * scale)))
            for a, b in ((seg[visible] - origin) * scale).astype(int).tolist():
                pygame.draw.line(surface, c.line_color, a, b, width)
        for obj in env.road.objects:
            if np.abs(obj.position - centre).max() > self.view_radius + 10.0 and not hasattr(
                obj, "lane_indices"
            ):
                continue
            if hasattr(obj, "draw"):
                obj.draw(surface)
            else:
                RoadObjectGraphics.display(obj, surface, offscreen=True)
        for vehicle in env.road.vehicles:
            if np.abs(vehicle.position - centre).max() > self.view_radius + 5.0:
                continue
            if hasattr(vehicle, "draw"):
                vehicle.draw(surface)
            else:
                VehicleGraphics.display(vehicle, surface, offscreen=True)

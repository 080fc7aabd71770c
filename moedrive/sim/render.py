"""GIFs of closed-loop routes: the top-down view with the predicted waypoints, the target point and the name of
the expert that drove each frame (from the policy's ``info``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from moedrive.sim.camera import CameraConfig, TopDownCamera
from moedrive.sim.closed_loop import EpisodeConfig, StepState, run_route
from moedrive.sim.conventions import COMMAND_NAMES
from moedrive.sim.scenarios import RouteSpec

GIF_CAMERA = CameraConfig(height=128, width=256, meters_per_pixel=0.4)


class _FrameCollector:
    """``on_step`` callback: renders and annotates one frame every ``every`` steps."""

    def __init__(self, camera: TopDownCamera, scale: int, every: int, max_frames: int) -> None:
        self.camera, self.scale, self.every, self.max_frames = camera, scale, every, max_frames
        self.frames: list[Image.Image] = []

    def __call__(self, env, state: StepState) -> None:
        if state.step % self.every or len(self.frames) >= self.max_frames:
            return
        config = self.camera.config
        image = Image.fromarray(self.camera.render(env)).resize(
            (config.width * self.scale, config.height * self.scale), Image.NEAREST
        )
        draw = ImageDraw.Draw(image)

        def to_px(points):
            return config.ego_to_pixel(points) * self.scale

        for name, waypoints in (state.info.get("all_waypoints") or {}).items():
            if name != state.info.get("expert"):
                for u, v in to_px(np.asarray(waypoints)):
                    draw.ellipse([u - 2, v - 2, u + 2, v + 2], outline=(200, 200, 200))
        points = to_px(state.waypoints)
        for (u0, v0), (u1, v1) in zip(points[:-1], points[1:]):
            draw.line([u0, v0, u1, v1], fill=(255, 40, 40), width=2)
        for u, v in points:
            draw.ellipse([u - 3, v - 3, u + 3, v + 3], fill=(255, 40, 40))
        tu, tv = to_px(state.observation.target_point)
        draw.rectangle([tu - 3, tv - 3, tu + 3, tv + 3], outline=(40, 120, 255), width=2)
        expert = state.info.get("expert", "?")
        command = COMMAND_NAMES.get(state.observation.command, str(state.observation.command))
        reason = state.info.get("reason")
        text = f"expert: {expert}  v={state.observation.speed:4.1f} m/s  t={state.time:4.1f}s  {command}"
        if reason:
            text += f"  [{reason}]"
        draw.rectangle([0, 0, image.width, 14], fill=(0, 0, 0))
        draw.text((3, 1), text, fill=(255, 255, 255))
        self.frames.append(image)


def render_route_gif(
    spec: RouteSpec,
    policy,
    out_path: str | Path,
    camera: CameraConfig = GIF_CAMERA,
    scale: int = 2,
    every: int = 2,
    max_frames: int = 200,
    config: EpisodeConfig | None = None,
) -> dict:
    """Drive ``policy`` over one route and write an annotated GIF (one frame per ``every`` steps) to
    ``out_path``; return the route's record."""
    collector = _FrameCollector(TopDownCamera(camera), scale, every, max_frames)
    record = run_route(spec, policy, config=config, on_step=collector)
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    if collector.frames:
        frames = [f.convert("P", palette=Image.ADAPTIVE, colors=128) for f in collector.frames]
        frames[0].save(
            out_path,
            save_all=True,
            append_images=frames[1:],
            duration=int(100 * every),
            loop=0,
            optimize=False,
        )
    record["meta"]["gif"] = str(out_path)
    record["meta"]["gif_frames"] = len(collector.frames)
    return record

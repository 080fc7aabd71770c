"""Bench2Drive / CARLA leaderboard agent driving a moedrive checkpoint (GEMINUS and its ablations).

Run it with Bench2Drive's evaluation scripts (docs/carla_agent.md): ``TEAM_AGENT`` is this file, ``TEAM_CONFIG``
an agent config (:mod:`moedrive.agents.config`). Each step, as TCP's Bench2Drive agent does and as training saw it:

1. The cameras follow the checkpoint's ``data.dataset.camera`` (:data:`CAMERA_SENSORS`; a checkpoint without one,
   e.g. trained on synthetic data, is ``rgb_front``; any other option is refused in ``setup`` in one line):

   - ``rgb_front`` (1600x900, FOV 70, at x 0.80 m, z 1.60 m): CARLA's BGRA frame -> RGB, re-encoded as a JPEG
     of the dataset's quality (20) and decoded, then :func:`moedrive.data.bench2drive.camera.prepare_camera`
     with the checkpoint's ``image_size`` and ``camera_crop``;
   - ``tcp_three``: ``CAM_FRONT``, ``CAM_FRONT_LEFT`` and ``CAM_FRONT_RIGHT`` at Bench2DriveZoo's TCP agent's
     placements (1600x900, FOV 70; the side cameras at x 0.27 m, y -/+0.55 m, yaw -/+55 deg), and the image
     built exactly as that agent's ``tick`` does (:func:`tcp_three_image`): each frame JPEG quality 20 (with
     OpenCV's channel order), crops ``[:, :1400]``, ``[:, 200:1400]``, ``[:, 200:]``, left-front-right
     concatenation, torch bilinear resize (``align_corners=False``, no antialias) to ``image_size`` (256x900),
     byte cast. The model normalises it (a converted Zoo checkpoint in TCP's order of operations,
     ``model.image_encoder.normalize_order: tcp``).
2. GNSS ``[lat, lon, alt]`` -> CARLA world ``(x, y)`` (:func:`moedrive.agents.geo.gps_to_xy`, geo reference solved
   from the first route point); IMU compass (last of the 7 values; NaN -> 0); speedometer ``{"speed": m/s}``.
3. Route planner (min 4 m, max 50 m) over the leaderboard's downsampled global plan -> next route point and its
   command (CARLA RoadOption int); the point in the ego frame (forward, right) is the target point.
4. :meth:`moedrive.inference.Planner.plan` -> waypoints and the expert that drove; TCP's PID controller
   (:class:`moedrive.control.PIDController`) -> throttle, steer, brake; then, as Bench2DriveZoo's TCP agent
   does (config ``zoo_postprocess``, on by default), :func:`zoo_postprocess`'s throttle caps and full brake.
   Step 0 returns zero control without calling the model (config ``zero_first_step``, on by default), as TCP's
   agent does (``step < seq_len``, ``seq_len = 1``).
5. A per-step row (step, expert, uncertainty, throttle, steer, brake, ...) goes to the expert log
   (:mod:`moedrive.agents.expert_log`).

Across routes (Bench2Drive's ``leaderboard_evaluator.py``): the evaluator creates a new agent object per route,
calls ``set_global_plan`` *before* ``setup``, passes ``setup`` the agent-config string with one more
``+<route name>`` appended per route, asks ``sensors()`` on the first route only (the agent wrapper asks again per
route to spawn them), and calls ``destroy()`` after each route, also when ``setup`` failed half-way. So every
per-route state (PID, route planner, step counter, logs) lives on the agent object and is rebuilt in ``setup``;
the model is loaded once per process and kept between routes (config ``cache_model``; :func:`release_planner_cache`
frees it), since a 220-route evaluation would otherwise reload it 220 times.

Importing this module needs neither CARLA nor the leaderboard: the base class comes from
:mod:`moedrive.agents.leaderboard_compat` (the leaderboard's ``AutonomousAgent`` when importable, else a stand-in
with the same methods), the checkpoint is loaded in :meth:`MoEDriveAgent.setup`, and ``run_step`` returns a
``carla.VehicleControl`` only when ``carla`` can be imported (else a dataclass with throttle/steer/brake).
"""

from __future__ import annotations

import datetime
import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from moedrive.agents.config import AgentConfig, load_agent_config, split_agent_config_path
from moedrive.agents.expert_log import ExpertLog
from moedrive.agents.geo import clean_compass, gps_to_xy, solve_geo_reference
from moedrive.agents.leaderboard_compat import AutonomousAgent, Track, make_control
from moedrive.agents.route_planner import RoutePlanner, command_value
from moedrive.agents.sensors import (
    CAMERA_ID,
    CAMERA_SENSORS,
    DEFAULT_CAMERA,
    GPS_ID,
    IMU_ID,
    SPEED_ID,
    TCP_FRONT,
    TCP_LEFT,
    TCP_RIGHT,
    SensorDataError,
    bgra_to_rgb,
    gps_latlon,
    jpeg_roundtrip,
    sensor_data,
    tcp_three_image,
    world_xy,
)
from moedrive.control import PIDController
from moedrive.geometry import world_to_ego

ROUTE_MIN_DISTANCE = 4.0
ROUTE_MAX_DISTANCE = 50.0


def get_entry_point() -> str:
    """The leaderboard looks the agent class up by this name."""
    return "MoEDriveAgent"


class AgentSetupError(ValueError):
    """A checkpoint the agent cannot drive as trained (e.g. a camera it cannot provide); one line."""


def load_planner(checkpoint: str | Path, device: str, overrides: dict[str, Any]) -> Any:
    """Load a checkpoint through the inference API (imported here, so importing this module stays light)."""
    from moedrive.inference import CheckpointError, Planner, load_policy

    policy, ckpt = load_policy(checkpoint, overrides or None)
    dataset = (ckpt.get("datamodule_hyper_parameters") or {}).get("dataset") or {}
    if dataset.get("image_size") is None:
        raise CheckpointError(f"{checkpoint}: records no data.dataset.image_size")
    planner = Planner(policy, tuple(dataset["image_size"]), dataset.get("crop"), device)
    planner.camera = str(dataset.get("camera") or DEFAULT_CAMERA)  # type: ignore[attr-defined]
    return planner


def planner_camera(planner: Any, checkpoint: str | Path = "checkpoint") -> str:
    """The camera option the planner's checkpoint was trained on; one line when the agent cannot provide it."""
    camera = str(getattr(planner, "camera", None) or DEFAULT_CAMERA)
    if camera not in CAMERA_SENSORS:
        raise AgentSetupError(
            f"{checkpoint}: trained on data.dataset.camera={camera!r}, which this agent cannot provide "
            f"(it provides {sorted(CAMERA_SENSORS)})"
        )
    return camera


_PLANNER_CACHE: dict[tuple, Any] = {}
"""At most one loaded planner, keyed by checkpoint (path, size, mtime), device and overrides."""


def _planner_key(checkpoint: Path, device: str, overrides: dict[str, Any]) -> tuple:
    try:
        stat = os.stat(checkpoint)
        identity: tuple = (stat.st_size, stat.st_mtime_ns)
    except OSError:
        identity = (None, None)
    return (
        os.path.abspath(checkpoint),
        *identity,
        device,
        json.dumps(overrides, sort_keys=True, default=str),
    )


def cached_planner(checkpoint: Path, device: str, overrides: dict[str, Any]) -> Any:
    """The planner for this checkpoint, loaded once per process: a new route with the same checkpoint, device and
    overrides reuses it (the planner keeps no per-route state); anything else replaces it."""
    key = _planner_key(checkpoint, device, overrides)
    planner = _PLANNER_CACHE.get(key)
    if planner is None:
        release_planner_cache()
        planner = load_planner(checkpoint, device, overrides)
        _PLANNER_CACHE[key] = planner
    return planner


def release_planner_cache() -> None:
    """Drop the cached planner (and free CUDA's cached memory when it lived there)."""
    planners = list(_PLANNER_CACHE.values())
    _PLANNER_CACHE.clear()
    on_cuda = any(str(getattr(p, "device", "cpu")).startswith("cuda") for p in planners)
    del planners
    if on_cuda:
        import torch

        torch.cuda.empty_cache()


def zoo_postprocess(throttle: float, steer: float, brake: float, speed: float) -> tuple[float, float, float]:
    """Bench2DriveZoo's TCP agent's caps after the PID: throttle <= 0.05 above 1.5 m/s (1.0 m/s while steering
    more than 0.07), else <= 0.5; any brake becomes full brake with zero throttle."""
    speed_threshold = 1.0 if abs(steer) > 0.07 else 1.5
    throttle = float(np.clip(throttle, 0.0, 0.05 if speed > speed_threshold else 0.5))
    if brake > 0:
        brake = 1.0
    if brake > 0.5:
        throttle = 0.0
    return throttle, steer, brake


class MoEDriveAgent(AutonomousAgent):
    """Leaderboard agent: camera + GNSS + IMU + speedometer -> moedrive planner -> TCP PID -> vehicle control."""

    def setup(self, path_to_conf_file: str) -> None:
        self.track = Track.SENSORS
        config_path, save_name = split_agent_config_path(path_to_conf_file)
        self.config: AgentConfig = load_agent_config(config_path)
        stamp = datetime.datetime.now().strftime("%m_%d_%H_%M_%S")
        self.save_name = save_name or f"moedrive_{stamp}"
        device, overrides = self.config.resolved_device(), self.config.model_overrides()
        if self.config.cache_model:
            self.planner = cached_planner(self.config.checkpoint, device, overrides)
        else:
            release_planner_cache()
            self.planner = load_planner(self.config.checkpoint, device, overrides)
        self.camera = planner_camera(self.planner, self.config.checkpoint)
        self.controller = PIDController()
        save_path = os.environ.get("SAVE_PATH")
        self.route_dir = Path(save_path) / self.save_name if save_path else None
        log_dir = self.config.log_dir or self.route_dir or Path("agent_logs")
        self.expert_log: ExpertLog | None = ExpertLog(log_dir, self.save_name, self.config.log_format)
        self.route_planner: RoutePlanner | None = None
        self.geo_reference = (0.0, 0.0)
        self.step = -1
        self.metric_info: dict[int, Any] = {}
        self.last: dict[str, Any] = {}

    def set_global_plan(
        self, global_plan_gps: list[tuple[Any, Any]], global_plan_world_coord: list[tuple[Any, Any]]
    ):
        """The leaderboard's (downsampling) ``set_global_plan``; a new plan restarts the route planner."""
        super().set_global_plan(global_plan_gps, global_plan_world_coord)
        self.route_planner = None

    def sensors(self) -> list[dict[str, Any]]:
        """The checkpoint's cameras (:data:`CAMERA_SENSORS`; asked after ``setup``), GNSS, IMU, speedometer."""
        cameras = [dict(c) for c in CAMERA_SENSORS[getattr(self, "camera", None) or DEFAULT_CAMERA]]
        return cameras + [
            {
                "type": "sensor.other.imu",
                "x": -1.4, "y": 0.0, "z": 0.0, "roll": 0.0, "pitch": 0.0, "yaw": 0.0,
                "sensor_tick": 0.05,
                "id": IMU_ID,
            },
            {
                "type": "sensor.other.gnss",
                "x": -1.4, "y": 0.0, "z": 0.0, "roll": 0.0, "pitch": 0.0, "yaw": 0.0,
                "sensor_tick": 0.01,
                "id": GPS_ID,
            },
            {"type": "sensor.speedometer", "reading_frequency": 20, "id": SPEED_ID},
        ]  # fmt: skip

    # -- route ------------------------------------------------------------------------------------------------

    def _init_route(self) -> None:
        plan = getattr(self, "_global_plan", None)
        if not plan:
            raise RuntimeError("no global plan: the leaderboard calls set_global_plan before the first step")
        world = getattr(self, "_global_plan_world_coord", None)
        if world:
            lat, lon = gps_latlon(plan[0][0])
            x, y = world_xy(world[0][0])
            try:
                self.geo_reference = solve_geo_reference(lat, lon, x, y)
            except ValueError:
                self.geo_reference = (0.0, 0.0)  # same offset for ego and route: target points stay right
        lat_ref, lon_ref = self.geo_reference
        route = [(gps_to_xy(*gps_latlon(gps), lat_ref, lon_ref), command) for gps, command in plan]
        self.route_planner = RoutePlanner(ROUTE_MIN_DISTANCE, ROUTE_MAX_DISTANCE)
        self.route_planner.set_route(route)

    # -- per step ---------------------------------------------------------------------------------------------

    def tick(self, input_data: dict[str, Any]) -> dict[str, Any]:
        """Sensor data -> the model inputs and the ego state of this step."""
        image = self.camera_image(input_data)

        gps = np.asarray(sensor_data(input_data, GPS_ID), dtype=np.float64).reshape(-1)
        if gps.size < 2:
            raise SensorDataError(f"sensor {GPS_ID!r}: expected [lat, lon, alt], got {gps.tolist()}")
        imu = np.asarray(sensor_data(input_data, IMU_ID), dtype=np.float64).reshape(-1)
        if imu.size < 1:
            raise SensorDataError(f"sensor {IMU_ID!r}: expected 7 values (compass last), got {imu.tolist()}")
        speed_data = sensor_data(input_data, SPEED_ID)
        try:
            speed = float(speed_data["speed"])
        except (KeyError, TypeError, ValueError):
            raise SensorDataError(
                f"sensor {SPEED_ID!r}: expected {{'speed': m/s}}, got {speed_data!r}"
            ) from None
        if not math.isfinite(speed):
            speed = 0.0
        compass = clean_compass(imu[-1])
        if self.route_planner is None:
            self._init_route()
        position = gps_to_xy(gps[0], gps[1], *self.geo_reference)
        next_point, command = self.route_planner.run_step(position)  # type: ignore[union-attr]
        target = world_to_ego(next_point, position, compass)
        return {
            "image": image,
            "position": position,
            "compass": compass,
            "speed": speed,
            "target_point": target,
            "command": command_value(command),
        }

    def camera_image(self, input_data: dict[str, Any]) -> np.ndarray:
        """The model's ``uint8 [H, W, 3]`` image from this step's camera frame(s), for the checkpoint's camera."""
        if getattr(self, "camera", DEFAULT_CAMERA) == "tcp_three":
            return tcp_three_image(
                sensor_data(input_data, TCP_FRONT),
                sensor_data(input_data, TCP_LEFT),
                sensor_data(input_data, TCP_RIGHT),
                self.planner.image_size,
                self.config.jpeg_quality,
                self.planner.camera_crop,
            )
        rgb = bgra_to_rgb(sensor_data(input_data, CAMERA_ID))
        if self.config.jpeg_quality is not None:
            rgb = jpeg_roundtrip(rgb, self.config.jpeg_quality)
        # the training crop/resize; imported here because it imports torch
        from moedrive.data.bench2drive.camera import prepare_camera

        return prepare_camera(rgb, self.planner.image_size, self.planner.camera_crop)

    def run_step(self, input_data: dict[str, Any], timestamp: float) -> Any:
        if getattr(self, "planner", None) is None or getattr(self, "expert_log", None) is None:
            raise RuntimeError(
                "run_step before setup() or after destroy(): the leaderboard creates and sets up a new agent per route"
            )
        self.step += 1
        tick = self.tick(input_data)
        if self.step == 0 and self.config.zero_first_step:
            # Bench2DriveZoo's TCP agent returns zero control while step < seq_len (= 1), without the model
            self._log(timestamp, tick, None, None, 0.0, 0.0, 0.0)
            self.last = {"tick": tick, "plan": None, "pid": None}
            self._record_metric_info()
            return make_control(0.0, 0.0, 0.0)
        plan = self.planner.plan(
            tick["image"],
            tick["speed"],
            tick["target_point"],
            tick["command"],
            all_experts=self.config.all_experts,
        )
        pid = self.controller.control(plan.waypoints, tick["speed"], tick["target_point"])
        throttle, steer, brake = pid.throttle, pid.steer, pid.brake
        if self.config.zoo_postprocess:
            throttle, steer, brake = zoo_postprocess(throttle, steer, brake, tick["speed"])
        self._log(timestamp, tick, plan, pid, throttle, steer, brake)
        self.last = {"tick": tick, "plan": plan, "pid": pid}
        self._record_metric_info()
        return make_control(throttle, steer, brake)

    def _log(
        self,
        timestamp: float,
        tick: dict[str, Any],
        plan: Any,
        pid: Any,
        throttle: float,
        steer: float,
        brake: float,
    ) -> None:
        assert self.expert_log is not None
        self.expert_log.write(
            {
                "step": self.step,
                "timestamp": float(timestamp),
                "expert": None if plan is None else plan.expert,
                "expert_index": -1 if plan is None else int(plan.expert_index),
                "uncertainty": None if plan is None or plan.uncertainty is None else float(plan.uncertainty),
                "throttle": float(throttle),
                "steer": float(steer),
                "brake": float(brake),
                "speed": tick["speed"],
                "command": tick["command"],
                "target_x": float(tick["target_point"][0]),
                "target_y": float(tick["target_point"][1]),
                "desired_speed": None if pid is None else float(pid.desired_speed),
                "used_target": False if pid is None else bool(pid.used_target),
            }
        )

    def _record_metric_info(self) -> None:
        """Bench2Drive's efficiency/smoothness script reads ``$SAVE_PATH/<save_name>/metric_info.json`` (the
        leaderboard base class provides ``get_metric_info`` from the hero actor)."""
        getter = getattr(self, "get_metric_info", None)
        if self.route_dir is None or getter is None or getattr(self, "hero_actor", None) is None:
            return
        self.metric_info[self.step] = getter()
        if self.step % 100 == 0:
            self._write_metric_info()

    def _write_metric_info(self) -> None:
        if self.route_dir is None or not self.metric_info:
            return
        self.route_dir.mkdir(parents=True, exist_ok=True)
        (self.route_dir / "metric_info.json").write_text(
            json.dumps(self.metric_info, indent=1), encoding="utf-8"
        )

    def destroy(self) -> None:
        """End of a route: close the logs, write metric_info.json and drop every per-route object. Safe to call
        twice and after a ``setup`` that failed half-way (the evaluator's clean-up calls it then too). The model
        stays in the process cache for the next route unless ``cache_model`` is false."""
        log = getattr(self, "expert_log", None)
        if log is not None:
            log.close()
            self.expert_log = None
        if getattr(self, "metric_info", None):
            self._write_metric_info()
        self.metric_info = {}
        self.route_planner = None
        self.controller = None
        self.last = {}
        planner = getattr(self, "planner", None)
        self.planner = None
        config = getattr(self, "config", None)
        if planner is not None and config is not None and not config.cache_model:
            device = str(getattr(planner, "device", "cpu"))
            del planner
            if device.startswith("cuda"):
                import torch

                torch.cuda.empty_cache()

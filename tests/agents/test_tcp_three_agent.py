"""The agent with a ``tcp_three`` checkpoint: Bench2DriveZoo's three cameras, its image, its outputs.

The reference is a re-implementation of the Zoo agent's ``tick`` (tests/fixtures/tcp/zoo_tcp_model.py), fed the
same raw CARLA frames; a checkpoint converted from the fixture Zoo network drives routes through the
leaderboard-evaluator replay of test_bench2drive_agent.py.
"""

from __future__ import annotations

import importlib.util
import io
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from test_bench2drive_agent import ROUTES, RoadOption, _plan, _replay_evaluator, xy_to_gps

from moedrive.agents import bench2drive_agent as agent_module

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "tcp"
ZOO_CAMERAS = {  # team_code/tcp_b2d_agent.py sensors(): id -> (x, y, z, roll, pitch, yaw, width, height, fov)
    "CAM_FRONT": (0.80, 0.0, 1.60, 0.0, 0.0, 0.0, 1600, 900, 70),
    "CAM_FRONT_LEFT": (0.27, -0.55, 1.60, 0.0, 0.0, -55.0, 1600, 900, 70),
    "CAM_FRONT_RIGHT": (0.27, 0.55, 1.60, 0.0, 0.0, 55.0, 1600, 900, 70),
}


def load_zoo():
    name = "zoo_tcp_model_fixture"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, FIXTURES / "zoo_tcp_model.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


zoo = load_zoo()
REAL_LOAD_PLANNER = agent_module.load_planner


def camera_frame(seed: int) -> np.ndarray:
    """A CARLA-like ``uint8 [900, 1600, 4]`` BGRA frame: smooth colour ramps plus noise (JPEG has work to do)."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:900, 0:1600].astype(np.float32)
    base = np.stack(
        [
            (x * 0.15 + rng.integers(0, 255)) % 256,
            (y * 0.3 + rng.integers(0, 255)) % 256,
            ((x + y) * 0.1) % 256,
        ],
        -1,
    )
    image = np.clip(base + rng.normal(0, 18, base.shape), 0, 255).astype(np.uint8)
    return np.concatenate([image, np.full((900, 1600, 1), 255, np.uint8)], -1)


def pil_as_opencv(array: np.ndarray, quality: int) -> np.ndarray:
    """Stand-in for OpenCV's ``imencode('.jpg')`` + ``imdecode``, written for the reference side: OpenCV takes
    the array as B, G, R; PIL takes R, G, B. Encoding the channel-reversed array with PIL and reversing the
    decoded one back gives libjpeg the same planes as OpenCV does (checked against OpenCV itself below)."""
    buffer = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(array[:, :, ::-1])).save(buffer, "JPEG", quality=quality)
    return np.asarray(Image.open(io.BytesIO(buffer.getvalue())).convert("RGB"))[:, :, ::-1]


class CameraPlanner:
    """A planner stand-in that only says which camera its checkpoint was trained on."""

    image_size = (256, 900)
    camera_crop = None
    expert_names = ["global"]

    def __init__(self, camera: str | None) -> None:
        self.camera = camera


def _setup(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, planner) -> agent_module.MoEDriveAgent:
    monkeypatch.delenv("SAVE_PATH", raising=False)
    monkeypatch.setattr(agent_module, "load_planner", lambda *a: planner)
    agent_module.release_planner_cache()
    cfg = tmp_path / "agent.yaml"
    cfg.write_text("checkpoint: model.ckpt\ndevice: cpu\nlog_dir: logs\n")
    agent = agent_module.MoEDriveAgent("localhost", 2000, 0)
    agent.set_global_plan(*_plan([(0.0, -5.0 * k) for k in range(6)], [RoadOption.LANEFOLLOW] * 6))
    agent.setup(f"{cfg}+RouteScenario_1_rep0")
    return agent


def test_tcp_three_registers_the_zoo_agents_three_cameras(tmp_path, monkeypatch) -> None:
    agent = _setup(tmp_path, monkeypatch, CameraPlanner("tcp_three"))
    sensors = {s["id"]: s for s in agent.sensors()}
    assert set(sensors) == {*ZOO_CAMERAS, "imu", "gps", "speed"}
    for sensor_id, placement in ZOO_CAMERAS.items():
        s = sensors[sensor_id]
        assert s["type"] == "sensor.camera.rgb"
        keys = ("x", "y", "z", "roll", "pitch", "yaw", "width", "height", "fov")
        assert tuple(s[k] for k in keys) == placement, sensor_id
    agent.destroy()
    # a checkpoint without a camera option (synthetic data) and an rgb_front one: the front camera alone
    for camera in (None, "rgb_front"):
        agent = _setup(tmp_path, monkeypatch, CameraPlanner(camera))
        assert [s["id"] for s in agent.sensors() if s["type"] == "sensor.camera.rgb"] == ["rgb_front"]
        agent.destroy()
    agent_module.release_planner_cache()


def test_a_camera_the_agent_cannot_provide_is_refused_at_setup(tmp_path, monkeypatch) -> None:
    with pytest.raises(agent_module.AgentSetupError) as caught:
        _setup(tmp_path, monkeypatch, CameraPlanner("rgb_back"))
    message = str(caught.value)
    assert "\n" not in message
    assert "data.dataset.camera='rgb_back'" in message and "['rgb_front', 'tcp_three']" in message
    assert str(tmp_path / "model.ckpt") in message

    # the real loader reads the option from the checkpoint's data config
    from moedrive.testing import tiny_model
    from moedrive.training.module import MoEDriveModule

    module = MoEDriveModule(model=tiny_model({"name": "single"}))
    for camera in ("tcp_three", "rgb_left"):
        path = tmp_path / f"{camera}.ckpt"
        torch.save(
            {
                "hyper_parameters": dict(module.hparams),
                "state_dict": module.state_dict(),
                "datamodule_hyper_parameters": {"dataset": {"image_size": [32, 112], "camera": camera}},
            },
            path,
        )
        planner = REAL_LOAD_PLANNER(path, "cpu", {})
        assert planner.camera == camera
    with pytest.raises(agent_module.AgentSetupError, match="data.dataset.camera='rgb_left'"):
        agent_module.planner_camera(planner, path)


def test_tcp_three_image_equals_the_zoo_agents_tick() -> None:
    """Same raw frames: the agent's image and the Zoo tick's (JPEG via the PIL stand-in for OpenCV) are equal
    byte for byte; a plain RGB JPEG round trip (without OpenCV's channel order) would not be."""
    front, left, right = camera_frame(1), camera_frame(2), camera_frame(3)
    image = agent_module.tcp_three_image(front, left, right)
    expected = zoo.zoo_tick_image(front, left, right, pil_as_opencv)
    assert image.shape == (256, 900, 3) and image.dtype == np.uint8
    assert np.array_equal(image, expected)
    naive = zoo.zoo_tick_image(front, left, right, agent_module.jpeg_roundtrip)
    assert not np.array_equal(naive, expected)
    # without the JPEG step: the crops, concatenation, torch resize and byte cast alone
    no_jpeg = agent_module.tcp_three_image(front, left, right, jpeg_quality=None)
    assert np.array_equal(no_jpeg, zoo.zoo_tick_image(front, left, right, lambda a, q: a))
    # the panorama's columns: left[:, :1400] | front[:, 200:1400] | right[:, 200:], 4000 wide, then 900
    flat = [np.zeros((900, 1600, 4), np.uint8) for _ in range(3)]
    for k, frame in enumerate(flat):
        frame[..., 2] = 50 * (k + 1)  # red channel (BGRA): front 50, left 100, right 150
    panorama = agent_module.tcp_three_image(*flat, jpeg_quality=None).astype(int)
    # torch's bilinear resize of a flat image gives the value or a hair below it, depending on its thread count
    # (the weights' float sum), and the byte cast truncates (as the Zoo's does): within 1 of each camera's value
    for column, value in ((0, 100), (-1, 150), (450, 50)):  # the first column: left, the last: right, the
        assert set(panorama[:, column, 0].tolist()) <= {value - 1, value}, column  # middle of 900: front


def test_tcp_three_image_equals_opencv_zoo_tick() -> None:
    """The Zoo tick with OpenCV itself (run when opencv is installed)."""
    pytest.importorskip("cv2")
    front, left, right = camera_frame(4), camera_frame(5), camera_frame(6)
    assert np.array_equal(
        agent_module.tcp_three_image(front, left, right), zoo.zoo_tick_image(front, left, right, zoo.cv2_jpeg)
    )


@pytest.fixture(scope="module")
def converted_tcp(tmp_path_factory):
    from moedrive.convert import convert_tcp_checkpoint

    folder = tmp_path_factory.mktemp("tcp_agent")
    model = zoo.build_zoo_tcp(0)
    torch.save(zoo.lightning_checkpoint(model.state_dict()), folder / "zoo.ckpt")
    convert_tcp_checkpoint(folder / "zoo.ckpt", folder / "tcp.ckpt")
    return model, folder / "tcp.ckpt"


def test_a_converted_tcp_checkpoint_drives_several_routes(converted_tcp, tmp_path, monkeypatch) -> None:
    """Two routes in one process, as Bench2Drive's evaluator runs them: the three cameras registered, each
    step's image equal to the Zoo tick's on the same frames, the waypoints equal to the Zoo network's on the Zoo
    agent's normalised image (1e-5; checked on the first route: a 256x900 ResNet-34 pass costs seconds on CPU),
    the model loaded once."""
    monkeypatch.delenv("SAVE_PATH", raising=False)
    zoo_model, checkpoint = converted_tcp
    agent_module.release_planner_cache()
    loads = []
    monkeypatch.setattr(agent_module, "load_planner", lambda *a: loads.append(a) or REAL_LOAD_PLANNER(*a))
    cfg = tmp_path / "agent.yaml"
    cfg.write_text(f"checkpoint: {checkpoint}\ndevice: cpu\nlog_dir: logs\n")
    sent: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    bases = [camera_frame(10 + k) for k in range(3)]

    def tcp_input(x, y, compass, speed, frame=0):
        lat, lon = xy_to_gps(x, y)
        shift = 37 * len(sent)  # new content every step, without drawing three new frames
        frames = tuple(np.ascontiguousarray(np.roll(base, shift, axis=1)) for base in bases)
        sent.append(frames)
        return {
            "CAM_FRONT": (frame, frames[0]),
            "CAM_FRONT_LEFT": (frame, frames[1]),
            "CAM_FRONT_RIGHT": (frame, frames[2]),
            "gps": (frame, np.array([lat, lon, 0.0])),
            "imu": (frame, np.array([0.0, 0.0, 9.81, 0.0, 0.0, 0.0, compass])),
            "speed": (frame, {"speed": speed}),
        }

    routes = {name: (route, states[:2]) for name, (route, states) in list(ROUTES.items())[:2]}
    runs = _replay_evaluator(cfg, routes, make_input=tcp_input)
    assert len(loads) == 1
    step = 0
    for route, run in enumerate(runs):
        assert {s["id"] for s in run["sensors"]} == {*ZOO_CAMERAS, "imu", "gps", "speed"}
        assert len(run["controls"]) == 2
        for k, last in enumerate(run["steps"]):
            tick = last["tick"]
            front, left, right = sent[step]
            step += 1
            assert np.array_equal(tick["image"], zoo.zoo_tick_image(front, left, right, pil_as_opencv))
            if k == 0:
                assert last["plan"] is None  # the Zoo agent's zero control at step 0
                continue
            control = run["controls"][k]
            assert all(math.isfinite(v) for v in (control.throttle, control.steer, control.brake))
            if route > 0:
                continue
            command = torch.zeros(1, 6)
            command[0, tick["command"] - 1] = 1.0
            expected = zoo.zoo_outputs(
                zoo_model,
                {
                    "image": torch.from_numpy(tick["image"].copy()).permute(2, 0, 1)[None],
                    "speed": torch.tensor([tick["speed"]], dtype=torch.float32),
                    "target_point": torch.tensor(np.asarray(tick["target_point"])[None], dtype=torch.float32),
                    "command": command,
                },
            )["pred_wp"][0]
            assert np.abs(last["plan"].waypoints - expected.numpy()).max() <= 1e-5
    agent_module.release_planner_cache()

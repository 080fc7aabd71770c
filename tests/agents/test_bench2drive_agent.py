"""The Bench2Drive leaderboard agent, driven with fake leaderboard sensor data and a fake planner (no CARLA)."""

from __future__ import annotations

import enum
import json
import math
import subprocess
import sys
import types
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from moedrive.agents import bench2drive_agent as agent_module
from moedrive.agents.config import AgentConfigError, load_agent_config, split_agent_config_path
from moedrive.agents.geo import EARTH_RADIUS_EQUA, clean_compass, gps_to_xy, solve_geo_reference
from moedrive.agents.leaderboard_compat import VehicleControl, make_control
from moedrive.agents.route_planner import RoutePlanner
from moedrive.geometry import world_to_ego

K = math.pi / 180.0


class RoadOption(enum.Enum):  # CARLA's agents.navigation.local_planner.RoadOption values
    VOID = -1
    LEFT = 1
    RIGHT = 2
    STRAIGHT = 3
    LANEFOLLOW = 4
    CHANGELANELEFT = 5
    CHANGELANERIGHT = 6


def xy_to_gps(x: float, y: float, lat_ref: float = 0.0, lon_ref: float = 0.0) -> tuple[float, float]:
    """Forward Mercator (CARLA's world -> geolocation), written independently of the code under test."""
    s = math.cos(lat_ref * K)
    lon = lon_ref + x / (s * EARTH_RADIUS_EQUA * K)
    m = math.log(math.tan((90.0 + lat_ref) * math.pi / 360.0)) - y / (s * EARTH_RADIUS_EQUA)
    lat = math.atan(math.exp(m)) * 360.0 / math.pi - 90.0
    return lat, lon


@dataclass
class FakePlan:
    waypoints: np.ndarray
    expert: str
    expert_index: int
    uncertainty: float | None
    all_waypoints: dict | None = None


class FakePlanner:
    image_size = (64, 128)
    camera_crop = (0, 900, 200, 1400)
    expert_names = ["merging", "overtaking", "emergency_brake", "give_way", "traffic_sign", "global"]

    def __init__(self, waypoints: np.ndarray) -> None:
        self.waypoints = np.asarray(waypoints, dtype=np.float64)
        self.calls: list[dict] = []

    def plan(self, image, speed, target_point, command, all_experts=False) -> FakePlan:
        step = len(self.calls)
        self.calls.append(
            {"image": image, "speed": speed, "target": np.array(target_point), "command": command}
        )
        index = [0, 4, 5][step % 3]
        return FakePlan(
            self.waypoints, self.expert_names[index], index, 0.1 * (step + 1) if index != 5 else None
        )


PLAIN = "zoo_postprocess: false\nzero_first_step: false\n"  # the spec's plain PID, the model from step 0

STRAIGHT_WP = np.array([[2.0, 0.0], [4.0, 0.0], [6.0, 0.0], [8.0, 0.0]])
TURN_WP = np.array([[2.0, 0.5], [4.0, 1.5], [6.0, 3.0], [8.0, 5.0]])


def _frame(b: int = 10, g: int = 20, r: int = 200) -> np.ndarray:
    image = np.empty((900, 1600, 4), dtype=np.uint8)
    image[..., 0], image[..., 1], image[..., 2], image[..., 3] = b, g, r, 255
    return image


def _input(x: float, y: float, compass: float, speed: float, ref=(0.0, 0.0), frame: int = 0) -> dict:
    lat, lon = xy_to_gps(x, y, *ref)
    return {
        "rgb_front": (frame, _frame()),
        "gps": (frame, np.array([lat, lon, 0.0])),
        "imu": (frame, np.array([0.0, 0.0, 9.81, 0.0, 0.0, 0.0, compass])),
        "speed": (frame, {"speed": speed}),
    }


def _plan(world_points, commands, ref=(0.0, 0.0)):
    gps = [
        ({"lat": la, "lon": lo, "z": 0.0}, c)
        for (la, lo), c in zip((xy_to_gps(*p, *ref) for p in world_points), commands)
    ]
    world = [
        (types.SimpleNamespace(location=types.SimpleNamespace(x=p[0], y=p[1], z=0.0)), c)
        for p, c in zip(world_points, commands)
    ]
    return gps, world


@pytest.fixture
def make_agent(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    monkeypatch.delenv("SAVE_PATH", raising=False)

    def build(
        waypoints=STRAIGHT_WP, route=None, commands=None, ref=(0.0, 0.0), extra_cfg: str = "", name="run"
    ):
        planner = FakePlanner(waypoints)
        loaded = {}

        def fake_load(checkpoint, device, overrides):
            loaded.update(checkpoint=checkpoint, device=device, overrides=overrides)
            return planner

        monkeypatch.setattr(agent_module, "load_planner", fake_load)
        agent_module.release_planner_cache()
        cfg = tmp_path / "agent.yaml"
        cfg.write_text(f"checkpoint: model.ckpt\ndevice: cpu\ntau: 0.3\nlog_dir: logs\n{extra_cfg}")
        agent = agent_module.MoEDriveAgent("localhost", 2000, False)
        route = route if route is not None else [(0.0, -5.0 * k) for k in range(11)]
        commands = commands if commands is not None else [RoadOption.LANEFOLLOW] * len(route)
        agent.set_global_plan(*_plan(route, commands, ref))
        agent.setup(f"{cfg}+{name}")
        return agent, planner, loaded

    return build


# --- import without CARLA ------------------------------------------------------------------------------------


def test_module_imports_without_carla() -> None:
    code = (
        "import sys\n"
        "import moedrive.agents.bench2drive_agent as m\n"
        "assert 'carla' not in sys.modules, 'carla imported'\n"
        "assert 'leaderboard' not in sys.modules\n"
        "assert 'torch' not in sys.modules  # the checkpoint and camera code load in setup / at the first step\n"
        "assert m.get_entry_point() == 'MoEDriveAgent'\n"
        "from moedrive.agents.leaderboard_compat import StandInAutonomousAgent\n"
        "assert issubclass(m.MoEDriveAgent, StandInAutonomousAgent)\n"
        "print('ok')\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "ok"
    assert "carla" not in sys.modules


def test_control_type_with_and_without_carla(monkeypatch: pytest.MonkeyPatch) -> None:
    plain = make_control(0.5, -0.25, 0.0)
    assert isinstance(plain, VehicleControl)
    assert (plain.throttle, plain.steer, plain.brake) == (0.5, -0.25, 0.0)

    class FakeVehicleControl:
        throttle = steer = brake = 0.0

    monkeypatch.setitem(sys.modules, "carla", types.SimpleNamespace(VehicleControl=FakeVehicleControl))
    control = make_control(0.5, -0.25, 1.0)
    assert isinstance(control, FakeVehicleControl)
    assert (control.throttle, control.steer, control.brake, control.hand_brake) == (0.5, -0.25, 1.0, False)


# --- GNSS, frames, route planner -----------------------------------------------------------------------------


def test_gps_to_xy_known_values() -> None:
    assert gps_to_xy(0.0, 0.0) == pytest.approx([0.0, 0.0], abs=1e-9)
    metres_per_milli_degree = EARTH_RADIUS_EQUA * 0.001 * math.pi / 180.0  # 111.3194908 m
    assert metres_per_milli_degree == pytest.approx(111.31949079, abs=1e-6)
    assert gps_to_xy(0.0, 0.001) == pytest.approx([111.31949079, 0.0], abs=1e-6)  # east = +x
    x, y = gps_to_xy(0.001, 0.0)  # north = -y (CARLA's y points south)
    assert x == 0.0
    assert y == pytest.approx(-111.31949079, abs=1e-3)
    # with a geo reference the point (lat_ref, lon_ref) is the world origin and the scale is cos(lat_ref)
    assert gps_to_xy(42.0, 2.0, 42.0, 2.0) == pytest.approx([0.0, 0.0], abs=1e-6)
    assert gps_to_xy(42.0, 2.001, 42.0, 2.0)[0] == pytest.approx(111.31949079 * math.cos(42 * K), abs=1e-6)
    for point in [(123.4, -567.8), (-2500.0, 3672.9), (0.5, 0.25)]:
        assert gps_to_xy(*xy_to_gps(*point, 42.0, 2.0), 42.0, 2.0) == pytest.approx(point, abs=1e-6)


def test_solve_geo_reference() -> None:
    lat, lon = xy_to_gps(
        -497.6, 3672.9, 42.0, 2.0
    )  # Bench2Drive route 1711's first point, reference 42 N 2 E
    lat_ref, lon_ref = solve_geo_reference(lat, lon, -497.6, 3672.9)
    assert lat_ref == pytest.approx(42.0, abs=1e-9)
    assert lon_ref == pytest.approx(2.0, abs=1e-9)
    assert solve_geo_reference(0.0, 0.0, 0.0, 0.0) == pytest.approx((0.0, 0.0), abs=1e-12)
    with pytest.raises(ValueError, match="finite"):
        solve_geo_reference(float("nan"), 0.0, 0.0, 0.0)


def test_world_to_ego() -> None:
    north = world_to_ego((0.0, -5.0), (0.0, 0.0), 0.0)  # compass 0 = facing north = world -y
    assert north == pytest.approx([5.0, 0.0], abs=1e-12)
    assert world_to_ego((3.0, 0.0), (0.0, 0.0), 0.0) == pytest.approx([0.0, 3.0], abs=1e-12)  # east is right
    assert world_to_ego((10.0, 2.0), (5.0, 2.0), math.pi / 2) == pytest.approx([5.0, 0.0], abs=1e-12)  # east
    assert world_to_ego((0.0, 4.0), (0.0, 0.0), math.pi / 2) == pytest.approx(
        [0.0, 4.0], abs=1e-12
    )  # south=right
    assert world_to_ego((0.0, -5.0), (0.0, 0.0), clean_compass(float("nan"))) == pytest.approx(
        [5.0, 0.0], abs=1e-12
    )


def test_route_planner_pops_reached_points() -> None:
    planner = RoutePlanner(4.0, 50.0)
    planner.set_route(
        [((0.0, 0.0), 4), ((0.0, -5.0), 4), ((0.0, -10.0), RoadOption.RIGHT), ((0.0, -15.0), 4)]
    )
    point, command = planner.run_step((0.0, 0.0))
    assert (
        point.tolist() == [0.0, -5.0] and command == 4
    )  # nothing within 4 m beyond the start: keep the route
    point, command = planner.run_step((0.0, -2.0))  # (0, -5) is 3 m away: reached
    assert point.tolist() == [0.0, -10.0] and command == 2
    point, _ = planner.run_step((0.0, -13.5))  # (0, -10) 3.5 m and (0, -15) 1.5 m: the farthest reached wins
    assert point.tolist() == [0.0, -15.0]
    assert len(planner.route) == 2  # never fewer than two points
    point, _ = planner.run_step((0.0, -15.0))
    assert point.tolist() == [0.0, -15.0]


def test_route_planner_max_distance() -> None:
    planner = RoutePlanner(4.0, 50.0)
    # a loop that comes back near the start after 60 m: that far along it is not searched
    planner.set_route(
        [((0.0, 0.0), 4), ((30.0, 0.0), 4), ((30.0, 30.0), 4), ((2.0, 1.0), 4), ((0.0, -20.0), 4)]
    )
    point, _ = planner.run_step((0.0, 0.0))
    assert point.tolist() == [30.0, 0.0]
    with pytest.raises(ValueError, match="non-empty"):
        planner.set_route([])


# --- the agent -----------------------------------------------------------------------------------------------


def test_setup_config_and_sensors(make_agent, tmp_path: Path) -> None:
    agent, _, loaded = make_agent(name="RouteScenario_1711_rep0_Town12_ParkingCutIn_1_15_08_17")
    assert loaded == {"checkpoint": tmp_path / "model.ckpt", "device": "cpu", "overrides": {"tau": 0.3}}
    assert agent.save_name == "RouteScenario_1711_rep0_Town12_ParkingCutIn_1_15_08_17"
    sensors = {s["id"]: s for s in agent.sensors()}
    assert set(sensors) == {"rgb_front", "imu", "gps", "speed"}
    cam = sensors["rgb_front"]
    assert (cam["type"], cam["width"], cam["height"], cam["fov"], cam["x"], cam["z"]) == (
        "sensor.camera.rgb", 1600, 900, 70, 0.80, 1.60,
    )  # fmt: skip
    assert sensors["imu"]["type"] == "sensor.other.imu"
    assert sensors["gps"]["type"] == "sensor.other.gnss"
    assert sensors["speed"] == {"type": "sensor.speedometer", "reading_frequency": 20, "id": "speed"}


def test_target_point_command_and_camera(make_agent) -> None:
    route = [(0.0, -5.0 * k) for k in range(11)]
    commands = [RoadOption.LANEFOLLOW] * 11
    commands[2] = RoadOption.RIGHT
    agent, planner, _ = make_agent(route=route, commands=commands, extra_cfg="jpeg_quality: null\n" + PLAIN)
    agent.run_step(_input(0.0, 0.0, 0.0, 3.0), 0.05)
    agent.run_step(_input(0.0, -2.0, 0.0, 3.0), 0.10)
    agent.run_step(_input(0.0, -7.0, float("nan"), 3.0), 0.15)  # NaN compass: treated as north
    first, second, third = planner.calls
    assert first["target"] == pytest.approx([5.0, 0.0], abs=1e-6)  # (0, -5): 5 m ahead
    assert first["command"] == 4
    assert second["target"] == pytest.approx([8.0, 0.0], abs=1e-6)  # (0, -5) reached -> (0, -10), RIGHT
    assert second["command"] == 2
    assert third["target"] == pytest.approx([8.0, 0.0], abs=1e-6)  # (0, -10) reached -> (0, -15)
    assert third["command"] == 4
    assert first["speed"] == 3.0
    image = first["image"]
    assert image.shape == (64, 128, 3) and image.dtype == np.uint8
    assert (image == np.array([200, 20, 10], dtype=np.uint8)).all()  # BGRA (10, 20, 200) -> RGB


def test_geo_reference_from_route_and_jpeg(make_agent) -> None:
    ref = (42.0, 2.0)
    route = [(-497.6 + 0.0, 3672.9 - 5.0 * k) for k in range(6)]
    agent, planner, _ = make_agent(route=route, ref=ref, extra_cfg=PLAIN)
    agent.run_step(_input(-497.6, 3672.9 - 0.5, 0.0, 0.0, ref=ref), 0.05)
    assert agent.geo_reference == pytest.approx(ref, abs=1e-9)
    assert agent.last["tick"]["position"] == pytest.approx([-497.6, 3672.4], abs=1e-6)  # = CARLA world x, y
    assert planner.calls[0]["target"] == pytest.approx([4.5, 0.0], abs=1e-6)
    image = planner.calls[0]["image"].astype(int)
    assert np.abs(image - np.array([200, 20, 10])).max() <= 6  # quality-20 JPEG of a flat colour


def test_pid_controls(make_agent) -> None:
    agent, _, _ = make_agent(waypoints=STRAIGHT_WP, extra_cfg=PLAIN)
    control = agent.run_step(_input(0.0, 0.0, 0.0, 3.0), 0.05)
    # desired speed 2 m / 0.5 s = 4 m/s; delta = clip(4 - 3, 0, 0.25) = 0.25;
    # throttle = 5 * 0.25 + 0.5 * 0.25 / 40 + 1.0 * 0.25 = 1.503 -> clipped to 0.75; aim straight ahead: steer 0
    assert isinstance(control, VehicleControl)
    assert (control.throttle, control.steer, control.brake) == (0.75, 0.0, 0.0)
    control = agent.run_step(_input(0.0, -1.0, 0.0, 4.5), 0.10)  # 4.5 / 4 > 1.1: brake
    assert (control.throttle, control.brake) == (0.0, 1.0)

    # a right turn; the route target (forward 20, right 10) has a larger angle than the aim point: aim used
    agent, _, _ = make_agent(
        waypoints=TURN_WP, route=[(0.0, 0.0), (10.0, -20.0), (20.0, -40.0)], extra_cfg=PLAIN
    )
    control = agent.run_step(_input(0.0, 0.0, 0.0, 5.0), 0.05)
    angle = math.degrees(math.pi / 2 - math.atan2(2.0, 0.5)) / 90.0  # aim = first waypoint (2, 0.5)
    assert angle == pytest.approx(0.155958, abs=1e-6)
    assert control.steer == pytest.approx(0.75 * angle + 0.75 * angle / 40 + 0.3 * angle)
    assert control.steer == pytest.approx(0.166681, abs=1e-6)
    desired = np.mean([math.hypot(2, 1), math.hypot(2, 1.5), math.hypot(2, 2)]) / 0.5
    delta = desired - 5.0
    assert control.throttle == pytest.approx(5.0 * delta + 0.5 * delta / 40 + 1.0 * delta)
    assert control.brake == 0.0
    assert agent.last["pid"].used_target is False


@pytest.mark.parametrize(
    ("pid", "speed", "expected"),
    [
        ((0.6, 0.0, 0.0), 1.2, (0.5, 0.0, 0.0)),  # straight, 1.2 <= 1.5 m/s: cap 0.5
        ((0.6, 0.0, 0.0), 1.6, (0.05, 0.0, 0.0)),  # straight, above 1.5 m/s: cap 0.05
        ((0.6, 0.1, 0.0), 1.2, (0.05, 0.1, 0.0)),  # steering > 0.07: the threshold drops to 1.0 m/s
        ((0.6, -0.1, 0.0), 0.9, (0.5, -0.1, 0.0)),  # steering, below 1.0 m/s: cap 0.5
        ((0.3, 0.07, 0.0), 1.2, (0.3, 0.07, 0.0)),  # |steer| = 0.07 is not turning; under the cap
        ((0.3, 0.0, 0.2), 0.0, (0.0, 0.0, 1.0)),  # any brake -> full brake, zero throttle
        ((0.0, 0.2, 1.0), 5.0, (0.0, 0.2, 1.0)),
    ],
)
def test_zoo_postprocess_rules(pid, speed, expected) -> None:
    assert agent_module.zoo_postprocess(*pid, speed) == pytest.approx(expected)


def test_tcp_defaults_zero_first_step_and_caps(make_agent, tmp_path: Path) -> None:
    """By default the agent behaves as Bench2DriveZoo's TCP agent: zero control at step 0 with no model call,
    then the PID's throttle capped (0.75 -> 0.05 at 3 m/s going straight)."""
    agent, planner, _ = make_agent(waypoints=STRAIGHT_WP, name="RouteScenario_9_rep0")
    assert (agent.config.zoo_postprocess, agent.config.zero_first_step) == (True, True)
    first = agent.run_step(_input(0.0, 0.0, 0.0, 3.0), 0.05)
    assert (first.throttle, first.steer, first.brake) == (0.0, 0.0, 0.0)
    assert planner.calls == []  # the model did not run
    second = agent.run_step(_input(0.0, -0.1, 0.0, 3.0), 0.10)
    assert len(planner.calls) == 1
    assert (second.throttle, second.steer, second.brake) == (0.05, 0.0, 0.0)
    third = agent.run_step(_input(0.0, -0.2, 0.0, 4.5), 0.15)  # 4.5 / 4 > 1.1: the PID brakes -> full brake
    assert (third.throttle, third.brake) == (0.0, 1.0)
    agent.destroy()
    rows = [
        json.loads(line)
        for line in (tmp_path / "logs" / "RouteScenario_9_rep0.jsonl").read_text().splitlines()
    ]
    assert [r["step"] for r in rows] == [0, 1, 2]
    assert (rows[0]["expert"], rows[0]["expert_index"], rows[0]["desired_speed"]) == (None, -1, None)
    assert rows[0]["target_x"] == pytest.approx(5.0)  # the route planner already ran at step 0
    summary = json.loads((tmp_path / "logs" / "RouteScenario_9_rep0.summary.json").read_text())
    assert summary["steps"] == 3
    assert summary["expert_steps"] == {"merging": 1, "traffic_sign": 1}
    assert summary["expert_share"] == {"merging": 0.5, "traffic_sign": 0.5}


def test_tcp_behaviours_switch_off_separately(make_agent) -> None:
    agent, planner, _ = make_agent(waypoints=STRAIGHT_WP, extra_cfg="zero_first_step: false\n")
    control = agent.run_step(_input(0.0, 0.0, 0.0, 3.0), 0.05)  # the model runs at step 0; the caps stay on
    assert len(planner.calls) == 1
    assert (control.throttle, control.brake) == (0.05, 0.0)
    agent, planner, _ = make_agent(waypoints=STRAIGHT_WP, extra_cfg="zoo_postprocess: false\n")
    assert agent.run_step(_input(0.0, 0.0, 0.0, 3.0), 0.05).throttle == 0.0  # step 0: zero
    assert agent.run_step(_input(0.0, -0.1, 0.0, 3.0), 0.10).throttle == 0.75  # the plain PID's value
    agent, _, _ = make_agent(
        waypoints=STRAIGHT_WP, extra_cfg="zoo_postprocess: false\nzero_first_step: false\n"
    )
    assert agent.run_step(_input(0.0, 0.0, 0.0, 1.0), 0.05).throttle == 0.75


def test_expert_log_rows_and_summary(make_agent, tmp_path: Path) -> None:
    agent, _, _ = make_agent(name="RouteScenario_7_rep0", extra_cfg=PLAIN)
    controls = [agent.run_step(_input(0.0, -0.5 * i, 0.0, 3.0), 0.05 * (i + 1)) for i in range(5)]
    agent.destroy()
    log = tmp_path / "logs" / "RouteScenario_7_rep0.jsonl"
    rows = [json.loads(line) for line in log.read_text().splitlines()]
    assert [r["step"] for r in rows] == [0, 1, 2, 3, 4]
    assert [r["expert"] for r in rows] == ["merging", "traffic_sign", "global", "merging", "traffic_sign"]
    assert [r["expert_index"] for r in rows] == [0, 4, 5, 0, 4]
    assert [r["uncertainty"] for r in rows] == pytest.approx([0.1, 0.2, None, 0.4, 0.5])
    for row, control in zip(rows, controls):
        assert (row["throttle"], row["steer"], row["brake"]) == (
            control.throttle,
            control.steer,
            control.brake,
        )
    assert rows[0]["timestamp"] == pytest.approx(0.05)
    assert rows[0]["target_x"] == pytest.approx(5.0) and rows[0]["command"] == 4
    summary = json.loads((tmp_path / "logs" / "RouteScenario_7_rep0.summary.json").read_text())
    assert summary["steps"] == 5
    assert summary["expert_steps"] == {"merging": 2, "traffic_sign": 2, "global": 1}
    assert summary["mean_uncertainty"] == pytest.approx(0.3)
    agent.destroy()  # idempotent


def test_csv_log_under_save_path(make_agent, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SAVE_PATH", str(tmp_path / "eval"))
    cfg = tmp_path / "agent.json"
    cfg.write_text(
        json.dumps(
            {
                "checkpoint": "model.ckpt",
                "log_format": "csv",
                "zoo_postprocess": False,
                "zero_first_step": False,
            }
        )
    )
    monkeypatch.setattr(agent_module, "load_planner", lambda *a: FakePlanner(STRAIGHT_WP))
    agent_module.release_planner_cache()
    agent = agent_module.MoEDriveAgent()
    agent.set_global_plan(*_plan([(0.0, -5.0 * k) for k in range(4)], [4] * 4))
    agent.setup(f"{cfg}+RouteScenario_3_rep0")
    agent.run_step(_input(0.0, 0.0, 0.0, 3.0), 0.05)
    agent.destroy()
    lines = (tmp_path / "eval" / "RouteScenario_3_rep0" / "RouteScenario_3_rep0.csv").read_text().splitlines()
    assert lines[0].startswith("step,timestamp,expert,expert_index,uncertainty,throttle,steer,brake")
    assert lines[1].startswith("0,0.05,merging,0,0.1,0.75,0.0,0.0")


def test_bad_sensor_data(make_agent) -> None:
    agent, _, _ = make_agent()
    data = _input(0.0, 0.0, 0.0, 3.0)
    del data["gps"]
    with pytest.raises(agent_module.SensorDataError, match="sensor 'gps' missing"):
        agent.run_step(data, 0.05)
    data = _input(0.0, 0.0, 0.0, 3.0)
    data["rgb_front"] = (0, np.zeros((900, 1600), dtype=np.uint8))
    with pytest.raises(agent_module.SensorDataError, match="BGRA"):
        agent.run_step(data, 0.05)


def test_agent_config_errors(tmp_path: Path) -> None:
    path = tmp_path / "c.yaml"
    path.write_text("device: cpu\n")
    with pytest.raises(AgentConfigError, match="missing key 'checkpoint'"):
        load_agent_config(path)
    path.write_text("checkpoint: a.ckpt\ntaus: 0.3\n")
    with pytest.raises(AgentConfigError, match=r"unknown key\(s\) \['taus'\]"):
        load_agent_config(path)
    path.write_text("checkpoint: a.ckpt\njpeg_quality: 0\n")
    with pytest.raises(AgentConfigError, match="jpeg_quality"):
        load_agent_config(path)
    with pytest.raises(AgentConfigError, match="cannot read"):
        load_agent_config(tmp_path / "absent.yaml")
    assert split_agent_config_path(f"{path}+Route_1") == (str(path), "Route_1")
    assert split_agent_config_path(str(path)) == (str(path), None)
    path.write_text("checkpoint: a.ckpt\nzero_first_step: 1\n")
    with pytest.raises(AgentConfigError, match="'zero_first_step' must be true or false"):
        load_agent_config(path)


def test_split_agent_config_path_with_the_evaluators_growing_string(tmp_path: Path) -> None:
    path = tmp_path / "agent.yaml"
    path.write_text("checkpoint: a.ckpt\n")
    grown = str(path)
    for k, name in enumerate(
        ["RouteScenario_1_rep0_Town12_A_1_x", "RouteScenario_2_rep0_Town13_B_3_y", "R_3"]
    ):
        grown = grown + "+" + name  # leaderboard_evaluator.py: args.agent_config + '+' + save_name, per route
        assert split_agent_config_path(grown) == (str(path), name), k
    # a '+' inside the config's own path: the shortest '+'-prefix that is a file
    odd = tmp_path / "runs+v2" / "agent+b.yaml"
    odd.parent.mkdir()
    odd.write_text("checkpoint: a.ckpt\n")
    assert split_agent_config_path(f"{odd}+Route_1+Route_2") == (str(odd), "Route_2")
    assert split_agent_config_path(str(odd)) == (str(odd), None)
    # nothing exists: the part before the first '+' (loading it then names that path)
    assert split_agent_config_path("/nowhere/agent.yaml+R1+R2") == ("/nowhere/agent.yaml", "R2")


def test_end_to_end_with_a_real_checkpoint(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The real inference API: a tiny GEMINUS-style (dual-aware router) checkpoint through the agent config."""
    import torch

    from moedrive.testing import tiny_model
    from moedrive.training.module import MoEDriveModule

    monkeypatch.delenv("SAVE_PATH", raising=False)
    torch.manual_seed(0)
    module = MoEDriveModule(model=tiny_model({"name": "dual_aware", "tau": 0.5}))
    checkpoint = {
        "hyper_parameters": dict(module.hparams),
        "state_dict": module.state_dict(),
        "datamodule_hyper_parameters": {"dataset": {"image_size": [32, 64], "crop": [0, 900, 200, 1400]}},
    }
    torch.save(checkpoint, tmp_path / "tiny.ckpt")
    cfg = tmp_path / "agent.yaml"
    cfg.write_text("checkpoint: tiny.ckpt\ndevice: cpu\ntau: 0.0\nlog_dir: logs\n")
    agent = agent_module.MoEDriveAgent()
    agent.set_global_plan(*_plan([(0.0, -5.0 * k) for k in range(6)], [RoadOption.LANEFOLLOW] * 6))
    agent.setup(f"{cfg}+RouteScenario_1_rep0")
    assert agent.planner.image_size == (32, 64)
    assert agent.planner.camera_crop == (0, 900, 200, 1400)
    controls = [agent.run_step(_input(0.0, -0.5 * i, 0.0, 2.0), 0.05 * (i + 1)) for i in range(3)]
    agent.destroy()
    rows = [
        json.loads(line)
        for line in (tmp_path / "logs" / "RouteScenario_1_rep0.jsonl").read_text().splitlines()
    ]
    assert len(rows) == 3
    assert rows[0]["expert"] is None  # the zero-control first step
    # tau = 0: every frame is uncertain enough for the global expert
    assert {r["expert"] for r in rows[1:]} == {"global"}
    assert all(0.0 <= r["uncertainty"] <= 1.0 for r in rows[1:])
    for control in controls:
        assert (
            0.0 <= control.throttle <= 0.75 and -1.0 <= control.steer <= 1.0 and control.brake in (0.0, 1.0)
        )


# --- several routes in one process, as Bench2Drive's leaderboard_evaluator.py drives them ---------------------


ROUTES = {  # name -> (world route, per-step ego (x, y, compass, speed))
    "RouteScenario_1711_rep0_Town12_ParkingCutIn_1_15_08_17": (
        [(0.0, -5.0 * k) for k in range(12)],  # north
        [(0.0, -0.4 * i, 0.0, 2.0 + 0.1 * i) for i in range(8)],
    ),
    "RouteScenario_1773_rep0_Town12_Accident_2_15_09_02": (
        [(5.0 * k, 0.0) for k in range(12)],  # east
        [(0.4 * i, 0.0, math.pi / 2, 2.0 + 0.1 * i) for i in range(8)],
    ),
    "RouteScenario_2084_rep0_Town13_YieldToEmergencyVehicle_5_15_10_44": (
        [(0.0, 5.0 * k) for k in range(12)],  # south
        [(0.0, 0.4 * i, math.pi, 2.0 + 0.1 * i) for i in range(8)],
    ),
}


def _replay_evaluator(cfg: Path, routes: dict, agent_class=None, make_input=None) -> list[dict]:
    """What ``LeaderboardEvaluator._load_and_run_scenario`` does per route: a new agent object,
    ``set_global_plan`` before ``setup``, ``setup(args.agent_config)`` with ``'+' + save_name`` appended to the
    same string every route, ``sensors()`` kept from the first route (the agent wrapper asks again to spawn them),
    the scenario ticking ``agent()`` (``__call__`` -> ``run_step``), then ``destroy()`` in ``_cleanup``.
    ``make_input(x, y, compass, speed, frame)`` builds each step's sensor data (default: :func:`_input`)."""
    agent_class = agent_class or getattr(agent_module, agent_module.get_entry_point())
    make_input = make_input or _input
    agent_config = str(cfg)
    first_sensors = None
    out = []
    for name, (route, states) in routes.items():
        agent = agent_class("localhost", 2000, 0)
        agent.set_global_plan(*_plan(route, [RoadOption.LANEFOLLOW] * len(route)))
        agent_config = agent_config + "+" + name
        agent.setup(agent_config)
        sensors = agent.sensors()
        first_sensors = first_sensors or sensors
        assert sensors == first_sensors
        controls, targets, steps = [], [], []
        for i, (x, y, compass, speed) in enumerate(states):
            controls.append(agent(make_input(x, y, compass, speed, frame=i), 0.05 * (i + 1)))
            targets.append(agent.last["tick"]["target_point"].copy())
            steps.append(dict(agent.last))
        agent.destroy()
        out.append(
            {
                "name": name,
                "agent": agent,
                "controls": controls,
                "targets": targets,
                "steps": steps,
                "sensors": sensors,
                "config": agent_config,
            }
        )
    return out


def test_several_routes_in_one_process_like_the_evaluator(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("SAVE_PATH", raising=False)
    loads = []

    def fake_load(checkpoint, device, overrides):
        loads.append(checkpoint)
        return FakePlanner(STRAIGHT_WP)

    monkeypatch.setattr(agent_module, "load_planner", fake_load)
    agent_module.release_planner_cache()
    (tmp_path / "model.ckpt").write_bytes(b"weights")
    cfg = tmp_path / "agent.yaml"
    cfg.write_text("checkpoint: model.ckpt\ndevice: cpu\nlog_dir: logs\n")
    runs = _replay_evaluator(cfg, ROUTES)

    assert runs[2]["config"].count("+") == 3  # route 3 was set up from 'agent.yaml+R1+R2+R3'
    assert loads == [tmp_path / "model.ckpt"]  # the model loaded once for the three routes
    for run in runs:
        controls = run["controls"]
        assert len(controls) == 8
        for control in controls:
            assert isinstance(control, VehicleControl)
            values = (control.throttle, control.steer, control.brake)
            assert all(math.isfinite(v) for v in values), run["name"]
            assert (
                0.0 <= control.throttle <= 0.5
                and -1.0 <= control.steer <= 1.0
                and control.brake in (0.0, 1.0)
            )
        assert (controls[0].throttle, controls[0].steer, controls[0].brake) == (
            0.0,
            0.0,
            0.0,
        )  # step 0, per route
        assert controls[0].manual_gear_shift is False
        # each route's target comes from its own plan (straight ahead), not from the previous route's
        assert run["targets"][0] == pytest.approx([5.0, 0.0], abs=1e-6), run["name"]
        rows = [
            json.loads(line) for line in (tmp_path / "logs" / f"{run['name']}.jsonl").read_text().splitlines()
        ]
        assert [r["step"] for r in rows] == list(range(8))  # the step counter restarts per route
        assert json.loads((tmp_path / "logs" / f"{run['name']}.summary.json").read_text())["steps"] == 8
        agent = run["agent"]  # destroy() dropped the per-route state
        assert agent.planner is None and agent.route_planner is None and agent.expert_log is None
        with pytest.raises(RuntimeError, match="after destroy"):
            agent.run_step(_input(0.0, 0.0, 0.0, 1.0), 1.0)
    # same inputs relative to the route -> the same controls: no PID state leaks from one route into the next
    for a, b in zip(runs[0]["controls"], runs[1]["controls"]):
        assert (a.throttle, a.steer, a.brake) == pytest.approx((b.throttle, b.steer, b.brake), abs=1e-9)

    agent_module.release_planner_cache()  # cache_model: false -> one load per route, and nothing kept
    cfg.write_text("checkpoint: model.ckpt\ndevice: cpu\nlog_dir: logs2\ncache_model: false\n")
    _replay_evaluator(cfg, dict(list(ROUTES.items())[:2]))
    assert len(loads) == 3
    assert agent_module._PLANNER_CACHE == {}


def test_a_changed_checkpoint_is_reloaded_and_a_failed_setup_still_destroys(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("SAVE_PATH", raising=False)
    loads = []
    monkeypatch.setattr(
        agent_module, "load_planner", lambda c, d, o: loads.append(c) or FakePlanner(STRAIGHT_WP)
    )
    agent_module.release_planner_cache()
    ckpt = tmp_path / "model.ckpt"
    ckpt.write_bytes(b"v1")
    cfg = tmp_path / "agent.yaml"
    cfg.write_text("checkpoint: model.ckpt\nlog_dir: logs\n")
    one = dict(list(ROUTES.items())[:1])
    _replay_evaluator(cfg, one)
    ckpt.write_bytes(b"version 2")  # retrained between two evaluator runs in one process: not the stale model
    _replay_evaluator(cfg, one)
    assert len(loads) == 2

    # the evaluator calls destroy() in _cleanup also when setup raised ("Agent couldn't be set up")
    agent = agent_module.MoEDriveAgent("localhost", 2000, 0)
    with pytest.raises(AgentConfigError, match="cannot read"):
        agent.setup(f"{tmp_path / 'missing.yaml'}+RouteScenario_1_rep0")
    agent.destroy()
    agent.destroy()
    agent_module.release_planner_cache()


def test_a_real_checkpoint_over_two_routes_loads_once(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import torch

    from moedrive.testing import tiny_model
    from moedrive.training.module import MoEDriveModule

    monkeypatch.delenv("SAVE_PATH", raising=False)
    agent_module.release_planner_cache()
    torch.manual_seed(0)
    module = MoEDriveModule(model=tiny_model({"name": "dual_aware", "tau": 0.5}))
    torch.save(
        {
            "hyper_parameters": dict(module.hparams),
            "state_dict": module.state_dict(),
            "datamodule_hyper_parameters": {"dataset": {"image_size": [32, 64], "crop": [0, 900, 200, 1400]}},
        },
        tmp_path / "tiny.ckpt",
    )
    planners = []
    real_load = agent_module.load_planner
    monkeypatch.setattr(
        agent_module, "load_planner", lambda *a: planners.append(real_load(*a)) or planners[-1]
    )
    cfg = tmp_path / "agent.yaml"
    cfg.write_text("checkpoint: tiny.ckpt\ndevice: cpu\nlog_dir: logs\n")
    routes = dict(list(ROUTES.items())[:2])
    runs = _replay_evaluator(cfg, routes)
    assert len(planners) == 1
    assert len(agent_module._PLANNER_CACHE) == 1  # kept for the next route; destroy() did not free it
    for run in runs:
        assert len(run["controls"]) == 8
        for control in run["controls"][1:]:
            assert all(math.isfinite(v) for v in (control.throttle, control.steer, control.brake))
            assert (
                0.0 <= control.throttle <= 0.5
                and -1.0 <= control.steer <= 1.0
                and control.brake in (0.0, 1.0)
            )
        rows = [
            json.loads(line) for line in (tmp_path / "logs" / f"{run['name']}.jsonl").read_text().splitlines()
        ]
        assert rows[0]["expert"] is None and all(r["expert"] in planners[0].expert_names for r in rows[1:])
    agent_module.release_planner_cache()
    assert agent_module._PLANNER_CACHE == {}

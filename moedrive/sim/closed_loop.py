"""Closed-loop evaluation: drive a policy over routes and score them like the Bench2Drive leaderboard.

Per 10 Hz step: camera + measurements -> ``policy.act`` -> waypoints -> TCP's PID -> the documented
:class:`~moedrive.sim.control.ControlMapping` -> ``ContinuousAction`` -> two 20 Hz simulation sub-steps.

A route ends when the ego reaches its goal, collides (highway-env stops a crashed vehicle, so a collision ends
the route: status ``Failed``, the collision infraction recorded), strays more than ``route_deviation_m`` from the
route, stands still for ``blocked_time_s`` or runs out of time. Each route's result is a leaderboard record
(``status``, ``infractions`` with the leaderboard's keys and messages, ``scores``) plus ``meta`` (timings,
speeding, the expert that drove each step); :func:`evaluate_suite` writes them as ``_checkpoint.records``
with a ``global_record``.
"""

from __future__ import annotations

import json
import math
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from moedrive.control.pid import PIDController
from moedrive.evaluation.b2d_score import score_results
from moedrive.evaluation.score import closed_loop_score
from moedrive.sim import scoring
from moedrive.sim.camera import CameraConfig, TopDownCamera
from moedrive.sim.control import ControlMapping
from moedrive.sim.conventions import compass_from_heading, world_to_ego
from moedrive.sim.policies import DrivingObservation, split_output
from moedrive.sim.route import STOP_SPEED, STOP_ZONE
from moedrive.sim.scenarios import RouteSpec, make_env
from moedrive.sim.world import LIGHT_CODES, RED

POLICY_DT = 0.1  # s between policy steps (10 Hz)


@dataclass
class EpisodeConfig:
    camera: CameraConfig = field(default_factory=CameraConfig)
    control: ControlMapping = field(default_factory=ControlMapping)
    time_limit_s: float | None = None  # None: the scenario's own limit
    blocked_time_s: float = 15.0  # standing (< 0.1 m/s) this long ends the route ("got blocked")
    route_deviation_m: float = 15.0  # farther than this from the route path ends it ("deviated")
    outside_lanes_m: float = (
        3.0  # lateral distance from the route path that counts as outside the route lanes
    )
    post_goal_s: float = 0.0  # keep driving (and calling on_step) this long after the goal (recording)
    render: bool | None = None  # None: render when the policy needs the image (or on_step asks for it)


@dataclass
class StepState:
    """What the loop knows at one policy step (given to ``on_step`` callbacks)."""

    step: int
    time: float
    observation: DrivingObservation
    waypoints: np.ndarray
    info: dict
    control: object
    route_s: float
    target_world: np.ndarray
    light_state: int
    speed_limit: float
    after_goal: bool


def light_ahead(env, route_s: float, horizon: float = 60.0) -> tuple[int, object | None]:
    """(code of the next traffic light on the route within ``horizon`` m, the light) or (-1, None)."""
    front = route_s + env.vehicle.LENGTH / 2.0
    for stop in env.route.stop_lines:
        if stop.kind == "light" and -0.5 < stop.s - front < horizon:
            return LIGHT_CODES[stop.light.state], stop.light
    return -1, None


def observe(
    env, camera: TopDownCamera | None, route_s: float, lateral: float, step: int
) -> tuple[DrivingObservation, np.ndarray]:
    ego, route = env.vehicle, env.route
    target_world = route.target_point(route_s, ego.position)
    theta = compass_from_heading(ego.heading)
    obs = DrivingObservation(
        image=camera.render(env) if camera is not None else None,
        speed=float(ego.speed),
        target_point=world_to_ego(target_world, ego.position, theta).astype(np.float32),
        command=route.command(route_s, lateral),
        step=step,
        world=env,
    )
    return obs, target_world


class RouteMonitor:
    """Infractions, progress and termination of one route (the leaderboard's criteria, simplified)."""

    def __init__(self, env, spec: RouteSpec, config: EpisodeConfig) -> None:
        self.env, self.spec, self.config = env, spec, config
        self.route = env.route
        self.time_limit = config.time_limit_s or env.time_limit_s
        self.infractions: dict[str, list[str]] = {k: [] for k in scoring.INFRACTION_KEYS}
        self.s, _ = self.route.project(env.vehicle.position)
        self.best_s = self.s
        self.standing_since: float | None = None
        self.outside_m = 0.0
        self.driven_m = 0.0
        self.speeding_s = 0.0
        self.max_over_limit = 0.0
        self.status: str | None = None
        self.termination: str | None = None
        self.goal_time: float | None = None
        self.stopped_at: set[int] = set()  # stop signs' lines the ego came to a full stop at
        self._last_position = env.vehicle.position.copy()

    @property
    def completion(self) -> float:
        if self.goal_time is not None:
            return 100.0
        return self.route.completion(self.best_s)

    def update(self) -> str | None:
        """Account for the last step; return a final status if the route is over."""
        env, ego, c = self.env, self.env.vehicle, self.config
        previous_s = self.s
        self.s, lateral = self.route.project(ego.position, hint_s=self.s)
        self.best_s = max(self.best_s, self.s)
        step_m = float(np.linalg.norm(ego.position - self._last_position))
        self._last_position = ego.position.copy()
        self.driven_m += step_m
        x, y = (float(v) for v in ego.position)

        off_path = abs(lateral - self.route.offset_at(self.s))
        on_route_road = ego.lane_index[:2] in self.route.roads and ego.lane.on_lane(ego.position)
        if off_path > c.outside_lanes_m and not on_route_road:
            self.outside_m += step_m

        limit = self.route.speed_limit_at(self.s)
        over = float(ego.speed) - limit
        if over > 0.5:
            self.speeding_s += POLICY_DT
        self.max_over_limit = max(self.max_over_limit, over)

        front_before, front_now = previous_s + ego.LENGTH / 2.0, self.s + ego.LENGTH / 2.0
        for k, stop in enumerate(self.route.stop_lines):
            if stop.kind == "light" and front_before < stop.s <= front_now and stop.light.state == RED:
                self.infractions["red_light"].append(
                    scoring.leaderboard_message(
                        "red_light", id="-".join(map(str, stop.light.approach_lane)), x=x, y=y
                    )
                )
            elif stop.kind == "stop":
                if ego.speed < STOP_SPEED and stop.s - STOP_ZONE <= front_now <= stop.s + 0.5:
                    self.stopped_at.add(k)
                if front_before < stop.s <= front_now and k not in self.stopped_at:
                    self.infractions["stop_infraction"].append(
                        scoring.leaderboard_message("stop", id=k, x=x, y=y)
                    )

        if self.goal_time is None and self.s >= self.route.goal_s - 0.5:
            self.goal_time = env.sim_time
        if env.collision is not None:
            kind = env.collision.kind
            key = {
                "vehicle": "collisions_vehicle",
                "pedestrian": "collisions_pedestrian",
                "layout": "collisions_layout",
            }[kind]
            self.infractions[key].append(
                scoring.leaderboard_message("collision", type=env.collision.other, x=x, y=y)
            )
            return self._finish(scoring.STATUS_FAILED, "collision")
        if self.goal_time is not None:
            return self._finish(None, "goal")
        if off_path > c.route_deviation_m:
            self.infractions["route_dev"].append(scoring.leaderboard_message("route_dev", x=x, y=y))
            return self._finish(scoring.STATUS_DEVIATED, "route_deviation")
        if ego.speed < 0.1:
            self.standing_since = env.sim_time if self.standing_since is None else self.standing_since
            if env.sim_time - self.standing_since >= c.blocked_time_s:
                self.infractions["vehicle_blocked"].append(
                    scoring.leaderboard_message("vehicle_blocked", x=x, y=y)
                )
                return self._finish(scoring.STATUS_BLOCKED, "blocked")
        else:
            self.standing_since = None
        if env.sim_time >= self.time_limit - 1e-6:
            self.infractions["route_timeout"].append(scoring.leaderboard_message("route_timeout"))
            return self._finish(scoring.STATUS_TIMED_OUT, "timeout")
        return None

    def _finish(self, status: str | None, termination: str) -> str:
        self.termination = termination
        if self.outside_m > 0.0:
            pct = 100.0 * self.outside_m / max(self.route.length, 1e-6)
            self.infractions["outside_route_lanes"].append(
                scoring.leaderboard_message("outside_route_lanes", meters=self.outside_m, pct=min(pct, 100.0))
            )
        if status is None:  # reached the goal
            clean = not any(v for k, v in self.infractions.items() if k != "min_speed_infractions")
            status = scoring.STATUS_PERFECT if clean else scoring.STATUS_COMPLETED
        self.status = status
        return status


class RouteDrive:
    """One route driven step by step: :meth:`observe`, the policy, :meth:`advance`; :meth:`finish` at the end.

    :func:`run_route` drives one of these with ``policy.act``; :func:`drive_lockstep` drives several at once with
    one batched policy call per step. Both make the same simulator calls in the same order for a route.
    """

    def __init__(
        self,
        spec: RouteSpec,
        config: EpisodeConfig | None = None,
        needs_image: bool = True,
        on_step: Callable[[object, StepState], None] | None = None,
        render_for_callback: bool = False,
        index: int = 0,
    ) -> None:
        self.spec, self.index, self.on_step = spec, index, on_step
        self.config = config = config or EpisodeConfig()
        self.wall_start = time.perf_counter()
        self.env = env = make_env(spec)
        render = config.render if config.render is not None else (needs_image or render_for_callback)
        self.camera = TopDownCamera(config.camera) if render else None
        self.pid = PIDController()
        self.monitor = RouteMonitor(env, spec, config)
        self.experts: list[str] = []
        self.timings = {"policy": 0.0, "render": 0.0, "sim": 0.0}
        self.extra_steps = int(round(config.post_goal_s / POLICY_DT))
        self.status: str | None = None
        self.step, self.post_goal_collision, self.error = 0, False, None
        self.lateral = env.route.project(env.vehicle.position)[1]
        self.max_steps = int(math.ceil(self.monitor.time_limit / POLICY_DT)) + self.extra_steps + 2
        self.done = self.max_steps <= 0
        self._observed: tuple[DrivingObservation, np.ndarray] | None = None

    def observe(self) -> DrivingObservation:
        """The observation of the current step (camera rendered when needed)."""
        t0 = time.perf_counter()
        self._observed = observe(self.env, self.camera, self.monitor.s, self.lateral, self.step)
        self.timings["render"] += time.perf_counter() - t0
        return self._observed[0]

    def crash(self, exc: BaseException) -> None:
        """The policy raised: the leaderboard's ``Failed - Agent crashed``; the route ends."""
        self.error = f"{type(exc).__name__}: {exc}"
        self.status = scoring.STATUS_AGENT_CRASHED
        self.monitor.status, self.monitor.termination = self.status, "agent_error"
        self.done = True

    def advance(self, output: object, policy_s: float = 0.0, policy_name: str = "policy") -> None:
        """Apply the policy's output for the observed step (PID, on_step, two simulation sub-steps)."""
        assert self._observed is not None and not self.done, "observe() before advance()"
        obs, target_world = self._observed
        self._observed = None
        env, monitor, config = self.env, self.monitor, self.config
        waypoints, info = split_output(output)
        self.timings["policy"] += policy_s
        self.experts.append(str(info.get("expert", policy_name)))
        control = self.pid.control(waypoints, float(env.vehicle.speed), obs.target_point)
        if self.on_step is not None:
            light_code, _ = light_ahead(env, monitor.s)
            self.on_step(
                env,
                StepState(
                    self.step,
                    env.sim_time,
                    obs,
                    waypoints,
                    info,
                    control,
                    monitor.s,
                    target_world,
                    light_code,
                    env.route.speed_limit_at(monitor.s),
                    self.status is not None,
                ),
            )
        t3 = time.perf_counter()
        env.step(config.control.to_action(control))
        self.timings["sim"] += time.perf_counter() - t3
        self.step += 1
        if self.status is None:
            self.status = monitor.update()
            self.lateral = env.route.project(env.vehicle.position, hint_s=monitor.s)[1]
            if self.status is not None and (monitor.termination != "goal" or self.extra_steps == 0):
                self.done = True
        else:
            monitor.s, self.lateral = env.route.project(env.vehicle.position, hint_s=monitor.s)
            self.extra_steps -= 1
            if env.collision is not None:
                self.post_goal_collision = True
                self.done = True
            elif self.extra_steps <= 0:
                self.done = True
        if self.step >= self.max_steps:
            self.done = True

    def finish(self) -> dict:
        """The route's leaderboard record; closes the environment."""
        if self.status is None:  # defensive: the time limit always ends a route
            self.status = self.monitor._finish(scoring.STATUS_TIMED_OUT, "timeout")
        record = _record(
            self.spec,
            self.monitor,
            self.index,
            self.experts,
            self.timings,
            self.step,
            time.perf_counter() - self.wall_start,
            self.env,
        )
        record["meta"]["post_goal_collision"] = self.post_goal_collision
        if self.error is not None:
            record["meta"]["agent_error"] = self.error
        self.env.close()
        return record


def run_route(
    spec: RouteSpec,
    policy,
    config: EpisodeConfig | None = None,
    on_step: Callable[[object, StepState], None] | None = None,
    render_for_callback: bool = False,
    index: int = 0,
) -> dict:
    """Drive ``policy`` over one route; return its leaderboard record (see the module docstring).

    ``on_step(env, state)`` is called at every policy step with the state *before* the action is applied
    (the recorder writes frames from it). An exception raised by the policy ends the route with the
    leaderboard's ``Failed - Agent crashed``.
    """
    drive = RouteDrive(
        spec, config, getattr(policy, "needs_image", True), on_step, render_for_callback, index
    )
    policy.reset()
    name = getattr(policy, "name", "policy")
    while not drive.done:
        obs = drive.observe()
        t0 = time.perf_counter()
        try:
            output = policy.act(obs)
        except Exception as exc:  # the leaderboard scores an agent that raises as "Failed - Agent crashed"
            drive.crash(exc)
            break
        drive.advance(output, time.perf_counter() - t0, name)
    return drive.finish()


def drive_lockstep(
    routes: Sequence[RouteSpec],
    policy,
    batch: int,
    config: EpisodeConfig | None = None,
    on_route_done: Callable[[dict], None] | None = None,
) -> list[dict]:
    """Drive ``routes`` ``batch`` at a time in lock-step: one ``policy.act_batch`` call per step for all of them.

    For a stateless policy (it has ``act_batch``; :class:`~moedrive.sim.policies.PlannerPolicy`): the policy
    runs batched instead of frame by frame, the simulator calls of each route are those of :func:`run_route`.
    Every call is padded to ``batch`` frames, so a route's frames always go through the network in a batch of
    the same shape, whichever routes share it (a dispatching model's experts still see sub-batches whose sizes
    depend on them: its float rounding, and so its records, depend on the routes driven together). A finished
    route's slot takes the next route. A policy error
    in a batched call is retried frame by frame, so that only the route whose frame raises is ``Agent crashed``.
    Returns the records in the order of ``routes``.
    """
    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    name = getattr(policy, "name", "policy")
    records: list[dict | None] = [None] * len(routes)
    queue = list(enumerate(routes))[::-1]
    active: list[RouteDrive] = []
    while queue or active:
        while queue and len(active) < batch:
            index, spec = queue.pop()
            active.append(RouteDrive(spec, config, getattr(policy, "needs_image", True), index=index))
        observations = [d.observe() for d in active]
        t0 = time.perf_counter()
        try:
            outputs: list[object] = list(policy.act_batch(observations, pad_to=batch))
        except Exception:
            outputs = []
            for d, obs in zip(active, observations):
                try:
                    outputs.append(policy.act_batch([obs], pad_to=batch)[0])
                except Exception as exc:  # noqa: BLE001 - scored as the leaderboard scores it
                    d.crash(exc)
                    outputs.append(None)
        share = (time.perf_counter() - t0) / len(active)
        for d, output in zip(active, outputs):
            if not d.done:
                d.advance(output, share, name)
        for d in [d for d in active if d.done]:
            record = d.finish()
            records[d.index] = record
            if on_route_done is not None:
                on_route_done(record)
        active = [d for d in active if not d.done]
    return [r for r in records if r is not None]


def _record(
    spec: RouteSpec,
    monitor: RouteMonitor,
    index: int,
    experts: list[str],
    timings: dict,
    steps: int,
    wall_s: float,
    env,
) -> dict:
    completion = monitor.completion
    infractions = monitor.infractions
    composed = scoring.compose_route_score(completion, infractions)
    usage = Counter(experts)
    return {
        "index": index,
        "route_id": f"RouteScenario_{spec.route_id}_rep0",
        "scenario_name": spec.sim_type,
        "status": monitor.status,
        "num_infractions": sum(len(v) for v in infractions.values()),
        "infractions": infractions,
        "scores": {
            "score_route": round(completion, 4),
            "score_penalty": round(scoring.route_penalty(infractions), 6),
            "score_composed": round(composed, 4),
        },
        "meta": {
            "route_name": spec.name,
            "seed": spec.seed,
            "ability": spec.ability,
            "termination": monitor.termination,
            "route_length": round(monitor.route.length, 3),
            "duration_game": round(env.sim_time, 3),
            "duration_system": round(wall_s, 4),
            "steps": steps,
            "goal_time": monitor.goal_time,
            "driven_m": round(monitor.driven_m, 3),
            "speeding": {
                "time_over_limit_s": round(monitor.speeding_s, 2),
                "max_over_limit_mps": round(max(monitor.max_over_limit, 0.0), 3),
            },
            "timings_s": {k: round(v, 4) for k, v in timings.items()},
            "expert_log": experts,
            "expert_usage": {k: round(v / max(len(experts), 1), 4) for k, v in sorted(usage.items())},
            "scenario": {
                k: (float(v) if isinstance(v, (int, float, np.floating)) and not isinstance(v, bool) else v)
                for k, v in env.params.items()
            },
        },
    }


def global_record(records: Sequence[dict], routes_total: int | None = None) -> dict:
    """The leaderboard's ``global_record`` plus the Bench2Drive summary (DS, SR, per-ability success, per
    type), every figure from :func:`~moedrive.evaluation.score.closed_loop_score` (rounded for the summary)."""
    routes_total = routes_total or len(records)
    score = closed_loop_score(records, routes_total, "embedded")
    composed = [r["scores"]["score_composed"] for r in records]
    route = [r["scores"]["score_route"] for r in records]
    penalty = [r["scores"]["score_penalty"] for r in records]
    km = max(sum(r["meta"].get("driven_m", 0.0) for r in records) / 1000.0, 1e-6)
    infractions = {
        k: round(sum(len(r["infractions"][k]) for r in records) / km, 4) for k in scoring.INFRACTION_KEYS
    }
    abilities = {a: (None if v is None else round(v, 2)) for a, v in score["abilities"].items()}
    mean_ability = score["multi_ability_mean"]
    by_type: dict[str, list[dict]] = {}
    for r in records:
        by_type.setdefault(r["scenario_name"], []).append(r)
    per_type = {}
    for name, members in by_type.items():
        of_type = closed_loop_score(members, None, "embedded")
        per_type[name] = {
            "routes": of_type["routes_scored"],
            "successes": of_type["successes"],
            "driving_score": round(of_type["driving_score"], 3),
            "success_rate": round(of_type["success_rate"], 2),
        }
    return {
        "index": -1,
        "route_id": -1,
        "status": "Completed" if len(records) == routes_total else "Failed",
        "infractions": infractions,
        "scores_mean": {
            "score_composed": round(score["driving_score"], 4),
            "score_route": round(sum(route) / routes_total, 4),
            "score_penalty": round(scoring.mean(penalty), 6),
        },
        "scores_std_dev": {
            "score_composed": scoring.std(composed),
            "score_route": scoring.std(route),
            "score_penalty": scoring.std(penalty),
        },
        "meta": {
            "total_length": round(sum(r["meta"]["route_length"] for r in records), 3),
            "exceptions": [
                [r["route_id"], r["index"], r["status"]]
                for r in records
                if r["status"] not in scoring.SUCCESS_STATUSES
            ],
        },
        "driving_score": round(score["driving_score"], 4),
        "success_rate": round(score["success_rate"], 4),
        "ability_success": abilities,
        "multi_ability_mean": None if mean_ability is None else round(mean_ability, 4),
        "per_type": per_type,
    }


def results_file(records: Sequence[dict], routes_total: int) -> dict:
    """The leaderboard's results layout of ``records`` (of ``routes_total`` routes), scored under
    ``"b2d_scores"`` by :func:`moedrive.evaluation.b2d_score.score_results`."""
    records = list(records)
    data = {
        "_checkpoint": {
            "records": records,
            "global_record": global_record(records, routes_total),
            "progress": [len(records), routes_total],
        },
        "entry_status": "Finished",
        "eligible": True,
        "sensors": ["top_down_camera"],
        "values": [],
        "labels": [],
    }
    data["b2d_scores"] = score_results(data, routes_total, abilities="embedded")
    return data


def evaluate_suite(
    policy_factory: Callable[[], object],
    routes: Sequence[RouteSpec],
    out_json: str | Path | None = None,
    config: EpisodeConfig | None = None,
    progress: bool = True,
    label: str | None = None,
    batch: int = 1,
) -> dict:
    """Drive a fresh policy (``policy_factory()``, once; ``reset()`` per route) over ``routes``.

    ``batch > 1`` drives that many routes in lock-step with one batched policy call per step
    (:func:`drive_lockstep`) when the policy has ``act_batch``; otherwise routes run one after another.

    Returns (and writes to ``out_json`` when given) ``{"_checkpoint": {"records", "global_record", "progress"},
    "entry_status", "eligible", ...}`` in the leaderboard's results layout, with
    :func:`moedrive.evaluation.b2d_score.score_results` of the same file under ``"b2d_scores"``.
    """
    policy = policy_factory()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(
            total=len(routes),
            desc=label or f"closed loop ({getattr(policy, 'name', 'policy')})",
            unit="route",
        )
    if batch > 1 and hasattr(policy, "act_batch"):
        records = drive_lockstep(
            routes, policy, batch, config, on_route_done=(lambda _: bar.update()) if bar else None
        )
    else:
        records = []
        for index, spec in enumerate(routes):
            records.append(run_route(spec, policy, config=config, index=index))
            if bar is not None:
                bar.update()
    if bar is not None:
        bar.close()
    data = results_file(records, len(routes))
    if out_json is not None:
        out_json = Path(out_json)
        out_json.parent.mkdir(parents=True, exist_ok=True)
        out_json.write_text(json.dumps(data, indent=2, default=_json_default))
    return data


def _json_default(value):
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, float) and math.isnan(value):
        return None
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")

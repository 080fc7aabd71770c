"""Closed-loop policies for the embedded simulator.

A policy is any object with ``reset()`` and ``act(obs) -> waypoints`` or ``-> (waypoints, info)``, where the
waypoints are ``[K, 2]`` (forward, right) metres at 0.5 s spacing and ``info`` may name the expert that drove
(``{"expert": name}``; logged per step). ``obs`` is a :class:`DrivingObservation`. A policy that does not look
at the camera sets ``needs_image = False`` so the loop skips rendering.

* :class:`PlannerPolicy` drives a trained model through ``moedrive.inference.Planner``;
* :class:`SceneForcedPolicy` drives it with the scenario label for a router (``force_expert="scene"``): each
  route's frames through the expert of its scenario type's subset, a diagnosis of routing against experts;
* :class:`ExpertPolicy` is the privileged rule expert (reads ``obs.world``);
* :class:`ZeroPolicy` predicts zero waypoints: the PID brakes, nothing moves (a floor for the scores).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from moedrive.subsets import EMBEDDED_SCENARIO_TYPE_SUBSETS, SUBSETS, embedded_subset
from moedrive.types import NUM_WAYPOINTS

SCENE = "scene"
"""The ``force_expert`` value of :class:`SceneForcedPolicy`: each route through its scenario's scene expert."""


@dataclass
class DrivingObservation:
    image: np.ndarray | None  # [H, W, 3] uint8 camera frame (None when the policy does not need it)
    speed: float  # m/s
    target_point: np.ndarray  # [2] (forward, right) m, ~25 m ahead on the route
    command: int  # CARLA RoadOption
    step: int = 0
    world: Any = None  # privileged: the SimEnv (only the expert may read it)


class Policy(Protocol):
    def reset(self) -> None: ...

    def act(self, obs: DrivingObservation) -> np.ndarray | tuple[np.ndarray, dict]: ...


class ZeroPolicy:
    """Always predicts ``K`` zero waypoints (desired speed 0 -> the PID brakes)."""

    name = "zero"
    needs_image = False

    def __init__(self, num_waypoints: int = NUM_WAYPOINTS) -> None:
        self.num_waypoints = num_waypoints

    def reset(self) -> None:
        pass

    def act(self, obs: DrivingObservation) -> tuple[np.ndarray, dict]:
        return np.zeros((self.num_waypoints, 2), dtype=np.float32), {"expert": self.name}


class ExpertPolicy:
    """The privileged rule-based expert (:class:`moedrive.sim.expert.RuleExpert`) as a policy."""

    needs_image = False

    def __init__(self, config=None) -> None:
        from moedrive.sim.expert import RuleExpert

        self.expert = RuleExpert(config)
        self.name = self.expert.name

    def reset(self) -> None:
        self.expert.forget_episode()

    def act(self, obs: DrivingObservation) -> tuple[np.ndarray, dict]:
        if obs.world is None:
            raise ValueError("ExpertPolicy is privileged: it needs obs.world (the simulator env)")
        plan = self.expert.plan(obs.world)
        return plan.waypoints, {
            "expert": self.name,
            "reason": plan.reason,
            "desired_speed": plan.desired_speed,
        }


def prepare_image(image: np.ndarray, image_size: tuple[int, int], crop: tuple | None) -> np.ndarray:
    """The camera frame as the planner was trained on it (the Bench2Drive camera preparation training used)."""
    from moedrive.data.bench2drive.camera import prepare_camera

    return prepare_camera(image, image_size, crop)


class PlannerPolicy:
    """A trained planner (``moedrive.inference.Planner``) driving closed loop.

    ``info`` carries the routed expert's name and index and the router's uncertainty, which the evaluation
    logs per step (expert usage in closed loop).
    """

    needs_image = True

    def __init__(self, planner, all_experts: bool = False) -> None:
        self.planner = planner
        self.all_experts = all_experts
        self.name = "planner"

    @classmethod
    def from_checkpoint(
        cls,
        path: str,
        device: str = "cpu",
        overrides: dict | None = None,
        force_expert: str | None = None,
        runtime: dict | None = None,
    ) -> PlannerPolicy:
        from moedrive.inference import Planner

        return cls(
            Planner.from_checkpoint(
                path, device=device, overrides=overrides, force_expert=force_expert, runtime=runtime
            )
        )

    def reset(self) -> None:
        reset = getattr(self.planner, "reset", None)
        if callable(reset):
            reset()

    def _image(self, obs: DrivingObservation) -> np.ndarray:
        if obs.image is None:
            raise ValueError("PlannerPolicy needs the camera image")
        return prepare_image(
            obs.image, tuple(self.planner.image_size), getattr(self.planner, "camera_crop", None)
        )

    @staticmethod
    def _info(plan: Any, all_experts: bool) -> dict:
        info = {"expert": plan.expert, "expert_index": int(plan.expert_index)}
        if plan.uncertainty is not None:
            info["uncertainty"] = float(plan.uncertainty)
        if all_experts and plan.all_waypoints is not None:
            info["all_waypoints"] = {k: np.asarray(v).tolist() for k, v in plan.all_waypoints.items()}
        return info

    def act(self, obs: DrivingObservation) -> tuple[np.ndarray, dict]:
        plan = self.planner.plan(
            self._image(obs),
            float(obs.speed),
            np.asarray(obs.target_point, dtype=np.float32),
            int(obs.command),
            all_experts=self.all_experts,
        )
        return np.asarray(plan.waypoints, dtype=np.float32), self._info(plan, self.all_experts)

    def act_batch(
        self, observations: list[DrivingObservation], pad_to: int | None = None
    ) -> list[tuple[np.ndarray, dict]]:
        """``act`` for several routes' frames in one network call (the planner keeps no state between frames);
        the batch is padded to ``pad_to`` frames (copies of the last one) so its shape does not vary."""
        n = len(observations)
        rows = list(observations) + [observations[-1]] * max(0, (pad_to or n) - n)
        plans = self.planner.plan_batch(
            np.stack([self._image(o) for o in rows]),
            np.asarray([float(o.speed) for o in rows], dtype=np.float32),
            np.stack([np.asarray(o.target_point, dtype=np.float32) for o in rows]),
            np.asarray([int(o.command) for o in rows], dtype=np.int64),
            all_experts=self.all_experts,
        )
        return [
            (np.asarray(plans[i].waypoints, dtype=np.float32), self._info(plans[i], self.all_experts))
            for i in range(n)
        ]


class SceneForcedPolicy:
    """A planner whose router is the scenario label (an oracle): every frame of a route goes through the expert
    named after the subset its scenario type trains under (``merging`` for ``SimOnRampMerge``, ...), read from
    the privileged ``obs.world``. With the routed model and the Global Expert forced beside it, it tells a loss
    of routing from a starved or weak expert (``moedrive drive --force-expert scene``, the study's forced rows).

    A batch of frames is planned one expert at a time (the frames of each expert together, unpadded)."""

    needs_image = True

    def __init__(self, inner: PlannerPolicy) -> None:
        missing = [name for name in SUBSETS if name not in inner.planner.expert_names]
        if missing:
            raise ValueError(
                f"--force-expert {SCENE} needs an expert per subset ({', '.join(SUBSETS)}); the model's experts "
                f"are {', '.join(inner.planner.expert_names)}"
            )
        self.inner = inner
        self.name = "planner"

    @staticmethod
    def expert_for(obs: DrivingObservation) -> str:
        """The scene expert of the route ``obs`` belongs to (its simulator's scenario type)."""
        sim_type = getattr(obs.world, "sim_type", None)
        if sim_type not in EMBEDDED_SCENARIO_TYPE_SUBSETS:
            raise ValueError(f"--force-expert {SCENE}: the route's scenario type {sim_type!r} has no subset")
        return embedded_subset(sim_type)

    def reset(self) -> None:
        self.inner.reset()

    def act(self, obs: DrivingObservation) -> tuple[np.ndarray, dict]:
        self.inner.planner.force_expert(self.expert_for(obs))
        return self.inner.act(obs)

    def act_batch(
        self, observations: list[DrivingObservation], pad_to: int | None = None
    ) -> list[tuple[np.ndarray, dict]]:
        experts = [self.expert_for(obs) for obs in observations]
        out: list[Any] = [None] * len(observations)
        for name in dict.fromkeys(experts):  # in order of first appearance: the same calls on a re-run
            rows = [i for i, e in enumerate(experts) if e == name]
            self.inner.planner.force_expert(name)
            for i, result in zip(rows, self.inner.act_batch([observations[i] for i in rows])):
                out[i] = result
        return out


def _scene_forced(ckpt: str, device: str, runtime: dict | None = None) -> SceneForcedPolicy:
    from moedrive.inference import CheckpointError

    inner = PlannerPolicy.from_checkpoint(ckpt, device=device, runtime=runtime)
    try:
        return SceneForcedPolicy(inner)
    except ValueError as exc:
        raise CheckpointError(f"{ckpt}: {exc}") from None


POLICY_KINDS = ("planner", "expert", "zero")


def policy_factory(
    kind: str,
    ckpt: str | None = None,
    tau: float | None = None,
    device: str = "cpu",
    force_expert: str | None = None,
    runtime: dict | None = None,
) -> Callable[[], Policy]:
    """A zero-argument factory of the policy ``kind`` names (what ``evaluate_suite`` takes): ``planner`` loads
    ``ckpt`` (optionally at threshold ``tau``, or with every frame through expert ``force_expert``; ``"scene"``:
    each route's scene expert, :class:`SceneForcedPolicy`; ``runtime``: the image encoder's
    :class:`~moedrive.models.acceleration.RuntimeOptions`), ``expert`` and ``zero`` are the two reference
    policies."""
    if kind == "expert":
        return ExpertPolicy
    if kind == "zero":
        return ZeroPolicy
    if kind != "planner":
        raise ValueError(f"policy kind must be one of {', '.join(POLICY_KINDS)}, got {kind!r}")
    if not ckpt:
        raise ValueError("a planner policy needs a checkpoint")
    if force_expert is not None and tau is not None:
        raise ValueError("a forced expert takes every frame: a tau would change nothing")
    overrides = {"tau": tau} if tau is not None else None
    if force_expert == SCENE:
        return lambda: _scene_forced(ckpt, device, runtime)
    return lambda: PlannerPolicy.from_checkpoint(
        ckpt, device=device, overrides=overrides, force_expert=force_expert, runtime=runtime
    )


def split_output(output) -> tuple[np.ndarray, dict]:
    """A policy's ``act`` result as (waypoints [K, 2] float32, info dict)."""
    if isinstance(output, tuple):
        waypoints, info = output
    else:
        waypoints, info = output, {}
    waypoints = np.asarray(waypoints, dtype=np.float32).reshape(-1, 2)
    return waypoints, dict(info or {})

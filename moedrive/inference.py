"""Inference API: load a checkpoint with torch and timm alone, plan one frame or a batch.

Used by the embedded simulator's policy adapter, the Bench2Drive/CARLA agent and ``moedrive export``, so all of
them feed the model exactly what training fed it (image size and crop come from the checkpoint's data config).

Nothing here imports Lightning (``tests/test_inference.py`` blocks its import and still loads, plans and drives):
a checkpoint written by Lightning is a plain dict (``state_dict`` with ``policy.`` prefixes, ``hyper_parameters``
with the ``model`` config, ``datamodule_hyper_parameters``), read with ``torch.load(weights_only=True)``; the
policy is rebuilt from the saved model config with the same builder training uses.

The boundary between the two worlds is typed: :class:`PlannerInput` holds what a planner reads (image, speed,
target point, command) and nothing a training batch also carries (waypoints, scenario labels, teacher targets);
:meth:`Planner.plan_batch` returns a :class:`BatchPlan` (waypoints ``[B, K, 2]`` and the expert that drove each
sample).

Checkpoints are read by :mod:`moedrive.checkpoints` (the one reader, torch alone): a checkpoint that holds
pickled Python objects (a class, a function) is refused, since moedrive never unpickles code;
:func:`convert_checkpoint` re-saves one from a trusted source with plain types only (the refusal says how). Its
names are offered here too, as the inference API.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

from moedrive.checkpoints import (
    POLICY_PREFIX,
    CheckpointError,
    CheckpointRefusedError,
    conversion_command,
    convert_checkpoint,
    load_checkpoint,
    policy_state_dict,
    read_checkpoint,
)
from moedrive.types import COMMAND, IMAGE, NUM_COMMANDS, SPEED, TARGET_POINT, Batch

if TYPE_CHECKING:
    from moedrive.models.acceleration import RuntimeOptions

__all__ = [
    "POLICY_PREFIX",
    "BatchPlan",
    "CheckpointError",
    "CheckpointRefusedError",
    "Plan",
    "Planner",
    "PlannerInput",
    "command_one_hot",
    "commands_one_hot",
    "conversion_command",
    "convert_checkpoint",
    "load_checkpoint",
    "load_policy",
    "policy_state_dict",
    "read_checkpoint",
]

# --- inputs and outputs ------------------------------------------------------------------------------------------


def command_one_hot(command: int) -> torch.Tensor:
    """CARLA RoadOption (VOID -1, LEFT 1 ... CHANGELANERIGHT 6) -> 6-way one-hot (-1 maps to LANEFOLLOW)."""
    return commands_one_hot([command])[0]


def commands_one_hot(commands: Sequence[int] | np.ndarray | Tensor) -> torch.Tensor:
    """RoadOption values ``[B]`` -> one-hot ``[B, 6]`` float32 (-1 -> LANEFOLLOW, as TCP's agent does)."""
    values = [int(c) for c in (commands.tolist() if isinstance(commands, Tensor | np.ndarray) else commands)]
    out = torch.zeros(len(values), NUM_COMMANDS)
    for row, command in enumerate(values):
        if command == -1:
            command = 4
        if not 1 <= command <= NUM_COMMANDS:
            raise ValueError(f"navigation command {command} is not a CARLA RoadOption in -1, 1..6")
        out[row, command - 1] = 1.0
    return out


@dataclass(frozen=True)
class PlannerInput:
    """What a planner reads, batched: no training targets.

    Attributes:
        image: uint8 ``[B, 3, H, W]`` RGB, prepared as in training
            (:func:`moedrive.data.bench2drive.camera.prepare_camera`).
        speed: float32 ``[B]`` ego speed, m/s.
        target_point: float32 ``[B, 2]`` route target in the ego frame (forward, right), m.
        command: float32 ``[B, 6]`` one-hot navigation command (:func:`commands_one_hot`).
    """

    image: Tensor
    speed: Tensor
    target_point: Tensor
    command: Tensor

    def __post_init__(self) -> None:
        b = self.image.shape[0] if self.image.ndim == 4 else None
        problems = []
        if self.image.ndim != 4 or self.image.shape[1] != 3 or self.image.dtype != torch.uint8:
            problems.append(
                f"image must be uint8 [B, 3, H, W], got {self.image.dtype} {list(self.image.shape)}"
            )
        if list(self.speed.shape) != [b]:
            problems.append(f"speed must be [B={b}], got {list(self.speed.shape)}")
        if list(self.target_point.shape) != [b, 2]:
            problems.append(f"target_point must be [B={b}, 2], got {list(self.target_point.shape)}")
        if list(self.command.shape) != [b, NUM_COMMANDS]:
            problems.append(
                f"command must be one-hot [B={b}, {NUM_COMMANDS}], got {list(self.command.shape)}"
            )
        if problems:
            raise ValueError("PlannerInput: " + "; ".join(problems))

    @property
    def batch_size(self) -> int:
        return int(self.image.shape[0])

    @property
    def image_size(self) -> tuple[int, int]:
        return int(self.image.shape[2]), int(self.image.shape[3])

    @classmethod
    def from_arrays(
        cls,
        images: np.ndarray | Sequence[np.ndarray] | Tensor,
        speeds: Sequence[float] | np.ndarray | Tensor,
        target_points: Sequence[Sequence[float]] | np.ndarray | Tensor,
        commands: Sequence[int] | np.ndarray | Tensor,
    ) -> PlannerInput:
        """From camera frames ``[B, H, W, 3]`` uint8 (numpy, or a list of ``[H, W, 3]``; a torch tensor is read as
        ``[B, 3, H, W]``), speeds ``[B]`` (m/s), target points ``[B, 2]`` and RoadOption ints ``[B]``."""
        if isinstance(images, Tensor):
            image = images
        else:
            array = np.stack([np.asarray(i) for i in images]) if isinstance(images, list | tuple) else images
            array = np.asarray(array)
            if array.ndim != 4 or array.shape[-1] != 3 or array.dtype != np.uint8:
                raise ValueError(
                    f"images must be uint8 [B, H, W, 3] RGB (prepare them with "
                    f"moedrive.data.bench2drive.camera.prepare_camera); got {array.dtype} {list(array.shape)}"
                )
            array = np.ascontiguousarray(array)
            if not array.flags.writeable:  # e.g. a decoded JPEG; torch wants a writable buffer
                array = array.copy()
            image = torch.from_numpy(array).permute(0, 3, 1, 2)
        return cls(
            image=image,
            speed=torch.as_tensor(np.asarray(speeds, dtype=np.float32).reshape(-1)),
            target_point=torch.as_tensor(np.asarray(target_points, dtype=np.float32).reshape(-1, 2)),
            command=commands_one_hot(commands),
        )

    @classmethod
    def from_batch(cls, batch: Mapping[str, Tensor]) -> PlannerInput:
        """The input part of a training/evaluation batch (its targets are left behind)."""
        return cls(batch[IMAGE], batch[SPEED], batch[TARGET_POINT], batch[COMMAND])

    def to(self, device: torch.device | str) -> PlannerInput:
        return PlannerInput(
            self.image.to(device),
            self.speed.to(device, torch.float32),
            self.target_point.to(device, torch.float32),
            self.command.to(device, torch.float32),
        )

    def as_policy_batch(self) -> Batch:
        """The dict the policy's ``forward`` reads (see :mod:`moedrive.types`)."""
        return {IMAGE: self.image, SPEED: self.speed, TARGET_POINT: self.target_point, COMMAND: self.command}


@dataclass
class Plan:
    waypoints: np.ndarray
    """[K, 2] planned waypoints in the ego frame (x forward, y right), metres."""
    expert: str
    """Name of the expert that produced ``waypoints``."""
    expert_index: int
    uncertainty: float | None
    """Normalised router entropy U(x); None for a policy without a scenario router."""
    all_waypoints: dict[str, np.ndarray] | None = None
    """Every expert's trajectory (when asked for with ``all_experts=True``)."""


@dataclass
class BatchPlan:
    """The plans of a batch; ``plans[i]`` is sample ``i``'s :class:`Plan`."""

    waypoints: np.ndarray
    """[B, K, 2] planned waypoints (ego frame, m)."""
    expert_index: np.ndarray
    """int64 [B]: the expert that drove each sample (index into ``expert_names``)."""
    expert_names: list[str]
    uncertainty: np.ndarray | None = None
    """[B] normalised router entropy, or None without a scenario router."""
    all_waypoints: np.ndarray | None = None
    """[E, B, K, 2] every expert's trajectory (``all_experts=True``)."""

    @property
    def experts(self) -> list[str]:
        """The name of the expert that drove each sample."""
        return [self.expert_names[int(i)] for i in self.expert_index]

    def __len__(self) -> int:
        return int(self.waypoints.shape[0])

    def __getitem__(self, i: int) -> Plan:
        index = int(self.expert_index[i])
        every = None
        if self.all_waypoints is not None:
            every = {name: self.all_waypoints[e, i] for e, name in enumerate(self.expert_names)}
        return Plan(
            waypoints=self.waypoints[i],
            expert=self.expert_names[index],
            expert_index=index,
            uncertainty=None if self.uncertainty is None else float(self.uncertainty[i]),
            all_waypoints=every,
        )


# --- loading a policy -------------------------------------------------------------------------------------------


def _build_policy(model_cfg: dict[str, Any]) -> torch.nn.Module:
    """The policy from its saved config, with the builder training uses (no Lightning); the backbone's
    pretrained weights are not fetched, since the checkpoint's weights replace them right after."""
    from moedrive.models.policy import build_policy

    return build_policy(model_cfg, pretrained=False)


def _apply_overrides(model_cfg: dict[str, Any], overrides: dict[str, Any]) -> None:
    """``{"tau": 0.3}`` or dotted keys into the model config (``{"router.tau": 0.3}``)."""
    for key, value in overrides.items():
        path = ["router", "tau"] if key == "tau" else key.split(".")
        node = model_cfg
        for part in path[:-1]:
            if part not in node or not isinstance(node[part], dict):
                raise KeyError(f"override {key!r}: model config has no section {part!r}")
            node = node[part]
        if path[-1] not in node:
            raise KeyError(f"override {key!r}: model config has no key {path[-1]!r} (have {sorted(node)})")
        node[path[-1]] = value


def load_policy(
    path: str | Path, overrides: dict[str, Any] | None = None
) -> tuple[torch.nn.Module, dict[str, Any]]:
    """``(policy in eval mode, checkpoint)`` from a moedrive checkpoint; ``overrides`` change the model config
    before building (``{"router.tau": 0.3}``; ``tau`` alone is ``router.tau``)."""
    checkpoint = load_checkpoint(path)
    model_cfg = checkpoint["hyper_parameters"]["model"]
    if overrides:
        _apply_overrides(model_cfg, overrides)
    policy = _build_policy(model_cfg)
    try:
        policy.load_state_dict(policy_state_dict(checkpoint, path))
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()
        detail = " ".join(line.strip() for line in first[:3])
        raise CheckpointError(
            f"{path}: its weights do not fit the model its config builds (a checkpoint of another moedrive "
            f"version or layout?): {detail[:400]}"
        ) from None
    return policy.eval(), checkpoint


# --- the planner -------------------------------------------------------------------------------------------------


class Planner:
    """A trained policy ready to plan (eval mode, no gradients)."""

    def __init__(
        self,
        policy: torch.nn.Module,
        image_size: tuple[int, int],
        camera_crop: tuple[int, int, int, int] | None = None,
        device: str = "cpu",
    ) -> None:
        policy = getattr(policy, "policy", policy)  # a LightningModule holding the policy works too
        self.device = torch.device(device)
        self.policy = policy.to(self.device).eval()
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.camera_crop = tuple(camera_crop) if camera_crop else None  # type: ignore[assignment]

    @property
    def expert_names(self) -> list[str]:
        return list(self.policy.expert_names)

    @property
    def forced_expert(self) -> str | None:
        """The expert every frame goes through (:meth:`force_expert`), or None when the router chooses."""
        from moedrive.models.routers import ForcedRouter

        router = self.policy.router
        return router.expert_names[router.index] if isinstance(router, ForcedRouter) else None

    def force_expert(self, name: str | None) -> None:
        """Route every frame through expert ``name`` (its trajectory unscaled); None gives the router back.

        A diagnosis: whether a loss comes from the routing or from the expert itself. A name the model has not
        is a ``ValueError`` naming the model's experts.
        """
        from moedrive.models.routers import ForcedRouter

        router = self.policy.router
        router = router.router if isinstance(router, ForcedRouter) else router
        self.policy.router = router if name is None else ForcedRouter(router, name)

    @classmethod
    def from_checkpoint(
        cls,
        path: str | Path,
        device: str = "cpu",
        overrides: dict[str, Any] | None = None,
        runtime: RuntimeOptions | dict[str, Any] | None = None,
        force_expert: str | None = None,
    ) -> Planner:
        """Load a checkpoint for planning; ``runtime`` applies channels-last / bf16 / compile to the image
        encoder (see :mod:`moedrive.models.acceleration`; default: eager fp32); ``force_expert`` routes every
        frame through that expert (:meth:`force_expert`)."""
        policy, checkpoint = load_policy(path, overrides)
        dataset = (checkpoint.get("datamodule_hyper_parameters") or {}).get("dataset") or {}
        image_size = dataset.get("image_size")
        if image_size is None:
            raise CheckpointError(f"{path}: records no data.dataset.image_size")
        planner = cls(policy, tuple(image_size), dataset.get("crop"), device)
        if runtime is not None:
            from moedrive.models.acceleration import apply_runtime

            apply_runtime(planner.policy, runtime)
        if force_expert is not None:
            try:
                planner.force_expert(force_expert)
            except ValueError as exc:
                raise CheckpointError(f"{path}: {exc}") from None
        return planner

    def _check_size(self, inputs: PlannerInput) -> None:
        if inputs.image_size != self.image_size:
            raise ValueError(
                f"planner expects {self.image_size[0]}x{self.image_size[1]} images (the checkpoint's image_size; "
                f"prepare them with moedrive.data.bench2drive.camera.prepare_camera); got "
                f"{inputs.image_size[0]}x{inputs.image_size[1]}"
            )

    @torch.inference_mode()
    def plan_input(self, inputs: PlannerInput, all_experts: bool = False) -> BatchPlan:
        """Plan a typed batch (see :class:`PlannerInput`)."""
        self._check_size(inputs)
        output = self.policy(inputs.to(self.device).as_policy_batch(), all_experts=all_experts)
        uncertainty = output.routing.uncertainty
        every = None
        if all_experts and output.all_experts is not None:
            every = output.all_experts.waypoints.float().cpu().numpy()
        return BatchPlan(
            waypoints=output.waypoints.float().cpu().numpy(),
            expert_index=output.routing.assignment.cpu().numpy().astype(np.int64),
            expert_names=self.expert_names,
            uncertainty=None if uncertainty is None else uncertainty.float().cpu().numpy(),
            all_waypoints=every,
        )

    def plan_batch(
        self,
        images: np.ndarray | Sequence[np.ndarray] | Tensor,
        speeds: Sequence[float] | np.ndarray | Tensor,
        target_points: Sequence[Sequence[float]] | np.ndarray | Tensor,
        commands: Sequence[int] | np.ndarray | Tensor,
        all_experts: bool = False,
    ) -> BatchPlan:
        """Plan ``B`` frames at once: images ``[B, H, W, 3]`` uint8 RGB at ``image_size``, speeds ``[B]`` (m/s),
        target points ``[B, 2]`` (ego frame), RoadOption commands ``[B]`` -> :class:`BatchPlan` (waypoints
        ``[B, K, 2]``, the expert of each sample)."""
        return self.plan_input(PlannerInput.from_arrays(images, speeds, target_points, commands), all_experts)

    def plan(
        self,
        image: np.ndarray,
        speed: float,
        target_point: np.ndarray,
        command: int,
        all_experts: bool = False,
    ) -> Plan:
        """Plan from one prepared camera image (H x W x 3 uint8 RGB at ``image_size``) and the ego state."""
        image = np.asarray(image)
        if image.shape != (*self.image_size, 3) or image.dtype != np.uint8:
            raise ValueError(
                f"planner expects a {self.image_size[0]}x{self.image_size[1]}x3 uint8 RGB image "
                f"(prepare it with moedrive.data.bench2drive.camera.prepare_camera); got {image.shape} {image.dtype}"
            )
        return self.plan_batch(image[None], [speed], [target_point], [command], all_experts=all_experts)[0]

"""Inference API for closed-loop agents: load a checkpoint, plan one frame at a time.

Used by the embedded simulator's policy adapter and by the Bench2Drive/CARLA agent, so both feed the model
exactly what training fed it (image size and crop come from the checkpoint's data config).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from moedrive.types import NUM_COMMANDS

if TYPE_CHECKING:
    from moedrive.models.acceleration import RuntimeOptions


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


def command_one_hot(command: int) -> torch.Tensor:
    """CARLA RoadOption (VOID -1, LEFT 1 ... CHANGELANERIGHT 6) -> 6-way one-hot (-1 maps to LANEFOLLOW)."""
    command = int(command)
    if command == -1:
        command = 4
    if not 1 <= command <= NUM_COMMANDS:
        raise ValueError(f"navigation command {command} is not a CARLA RoadOption in -1, 1..6")
    one_hot = torch.zeros(NUM_COMMANDS)
    one_hot[command - 1] = 1.0
    return one_hot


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


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a moedrive checkpoint with weights-only unpickling (no arbitrary code runs)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {str(path)!r} does not exist")
    checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    if "hyper_parameters" not in checkpoint or "model" not in checkpoint["hyper_parameters"]:
        raise ValueError(f"{str(path)!r} is not a moedrive checkpoint (no hyper_parameters.model)")
    return checkpoint


class Planner:
    """A trained policy ready to plan single frames (eval mode, no gradients)."""

    def __init__(
        self,
        module: torch.nn.Module,
        image_size: tuple[int, int],
        camera_crop: tuple[int, int, int, int] | None = None,
        device: str = "cpu",
    ) -> None:
        self.module = module.to(device).eval()
        self.policy = module.policy
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.camera_crop = tuple(camera_crop) if camera_crop else None  # type: ignore[assignment]
        self.device = torch.device(device)

    @property
    def expert_names(self) -> list[str]:
        return list(self.policy.expert_names)

    @classmethod
    def from_checkpoint(
        cls,
        path: str | Path,
        device: str = "cpu",
        overrides: dict[str, Any] | None = None,
        runtime: RuntimeOptions | dict[str, Any] | None = None,
    ) -> Planner:
        """Load a checkpoint for planning; ``runtime`` applies channels-last / bf16 / compile to the image
        encoder (see :mod:`moedrive.models.acceleration`; default: eager fp32)."""
        from moedrive.models.acceleration import apply_runtime
        from moedrive.training.module import MoEDriveModule

        checkpoint = load_checkpoint(path)
        hparams = checkpoint["hyper_parameters"]
        model_cfg = hparams["model"]
        if overrides:
            _apply_overrides(model_cfg, overrides)
        module = MoEDriveModule(model=model_cfg, loss=hparams.get("loss"), optimizer=hparams.get("optimizer"))
        module.load_state_dict(checkpoint["state_dict"])
        dataset = (checkpoint.get("datamodule_hyper_parameters") or {}).get("dataset") or {}
        image_size = dataset.get("image_size")
        if image_size is None:
            raise ValueError(f"checkpoint {str(path)!r} records no data.dataset.image_size")
        planner = cls(module, tuple(image_size), dataset.get("crop"), device)
        if runtime is not None:
            apply_runtime(planner.policy, runtime)
        return planner

    @torch.inference_mode()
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
        batch = {
            "image": torch.from_numpy(np.array(image, copy=True)).permute(2, 0, 1)[None].to(self.device),
            "speed": torch.tensor([float(speed)], device=self.device),
            "target_point": torch.as_tensor(
                np.asarray(target_point, dtype=np.float32).reshape(1, 2), device=self.device
            ),
            "command": command_one_hot(command)[None].to(self.device),
        }
        output = self.policy(batch, all_experts=all_experts)
        index = int(output.routing.assignment[0])
        uncertainty = output.routing.uncertainty
        names = self.expert_names
        every = None
        if all_experts and output.all_experts is not None:
            trajectories = output.all_experts.waypoints[:, 0].cpu().numpy()
            every = {name: trajectories[e] for e, name in enumerate(names)}
        return Plan(
            waypoints=output.waypoints[0].cpu().numpy(),
            expert=names[index],
            expert_index=index,
            uncertainty=None if uncertainty is None else float(uncertainty[0]),
            all_waypoints=every,
        )

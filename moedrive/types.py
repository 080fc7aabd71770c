"""The typed contracts between moedrive's pieces.

A **batch** is a ``dict[str, Tensor]`` with the keys below (``B`` samples, ``K`` waypoints). Datasets produce
single samples with the same keys minus the batch dimension; the default collate stacks them.

=================== ============ ===========================================================================
key                 dtype/shape  meaning
=================== ============ ===========================================================================
``image``           uint8 B3HW   RGB camera image (the image encoder normalises it)
``speed``           f32 B        ego speed, m/s
``target_point``    f32 B2       route target point in the ego frame (x forward, y right), m
``command``         f32 B6       navigation command one-hot (CARLA RoadOption, -1 -> 4, minus 1)
``waypoints``       f32 BK2      ground-truth future waypoints in the ego frame (K = 4 at 2 Hz)
``scenario``        i64 B        single-label scenario subset id (router target; see moedrive.subsets)
``scenario_multi``  bool B5      every subset the sample belongs to (for "any label" router accuracy)
``teacher_feature`` f32 B1536    optional: teacher feature for distillation
``teacher_value``   f32 B1       optional: teacher value for distillation
=================== ============ ===========================================================================
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # torch-free at import: `moedrive data index` and the tools read these constants
    import torch
    from torch import Tensor

Batch = dict[str, "Tensor"]

IMAGE = "image"
SPEED = "speed"
TARGET_POINT = "target_point"
COMMAND = "command"
WAYPOINTS = "waypoints"
SCENARIO = "scenario"
SCENARIO_MULTI = "scenario_multi"
TEACHER_FEATURE = "teacher_feature"
TEACHER_VALUE = "teacher_value"

NUM_COMMANDS = 6
NUM_WAYPOINTS = 4
WAYPOINT_DT = 0.5  # seconds between waypoints
HORIZONS = tuple(f"{WAYPOINT_DT * (k + 1):.1f}" for k in range(NUM_WAYPOINTS))  # "0.5" .. "2.0"
TEACHER_FEATURE_DIM = 1536


@dataclass
class ExpertOutput:
    """What an expert bank returns for the samples it was asked to decode.

    With ``index`` given to the bank every tensor is per sample (``[B, ...]``); asked for all experts it
    carries a leading expert dimension (``[E, B, ...]``).
    """

    waypoints: Tensor  # [..., K, 2]
    value: Tensor | None = None  # [..., 1]
    feature: Tensor | None = None  # [..., 1536]


@dataclass
class RoutingDecision:
    """A router's decision for a batch.

    ``assignment`` indexes the router's ``expert_names`` (the expert bank's order). ``gate`` multiplies the
    chosen expert's waypoints (vanilla top-k); ``None`` means hard routing with weight one.
    ``logits``/``probs`` are over the routed (scene) experts; ``uncertainty`` is the normalised entropy U(x).
    """

    assignment: Tensor  # i64 [B]
    gate: Tensor | None = None  # [B]
    logits: Tensor | None = None  # [B, N]
    probs: Tensor | None = None  # [B, N]
    uncertainty: Tensor | None = None  # [B]
    topk_assignment: Tensor | None = None  # i64 [B, k] when more than one expert runs per sample
    topk_gate: Tensor | None = None  # [B, k]

    def slots(self) -> list[tuple[Tensor, Tensor | None]]:
        """(expert index per sample, gate per sample) for each expert a sample runs: one slot for top-1."""
        if self.topk_assignment is None:
            return [(self.assignment, self.gate)]
        gates = self.topk_gate
        return [
            (self.topk_assignment[:, j], None if gates is None else gates[:, j])
            for j in range(self.topk_assignment.shape[1])
        ]


@dataclass
class PolicyOutput:
    """Everything a forward pass of a :class:`~moedrive.models.policy.DrivingPolicy` produces."""

    waypoints: Tensor  # [B, K, 2] the trajectory the policy drives (routed expert, gate applied)
    routing: RoutingDecision
    routed: ExpertOutput  # per-sample outputs of the routed expert (before gating)
    speed: Tensor | None = None  # [B] predicted speed / 12
    dense: dict[int, ExpertOutput] = field(default_factory=dict)  # experts run on every sample (training)
    all_experts: ExpertOutput | None = None  # [E, B, ...] when every expert was asked for (analysis)
    feature: Tensor | None = None  # [B, D] what the router and experts read: F, or the shared join's output


def to_device(batch: Batch, device: torch.device | str) -> Batch:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}

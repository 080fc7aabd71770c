"""torchmetrics for open-loop evaluation: L2 per horizon, router accuracy, expert utilisation (Tables I, IV, V).

Per-subset conventions (a sample may belong to two subsets):

- router accuracy, *strict*: prediction == the sample's single-label target; per subset over the samples whose
  target is that subset. *any*: prediction is one of the sample's subsets; per subset over its members.
- expert utilisation per subset: over every sample that belongs to the subset.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor
from torchmetrics import Metric

from moedrive.subsets import SUBSETS
from moedrive.types import HORIZONS


class WaypointL2(Metric):
    """Mean L2 distance (m) between predicted and true waypoints at each horizon."""

    full_state_update = False

    def __init__(self, num_waypoints: int = len(HORIZONS)) -> None:
        super().__init__()
        self.add_state("error_sum", torch.zeros(num_waypoints, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("count", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, predicted: Tensor, target: Tensor) -> None:
        self.error_sum += torch.linalg.vector_norm(predicted.double() - target.double(), dim=-1).sum(0)
        self.count += predicted.shape[0]

    def compute(self) -> Tensor:
        return self.error_sum / self.count.clamp_min(1)


class RoutingStats(Metric):
    """Counts behind router accuracy and expert utilisation, overall and per subset."""

    full_state_update = False

    def __init__(self, num_experts: int, num_subsets: int = len(SUBSETS)) -> None:
        super().__init__()
        rows = num_subsets + 1  # row 0: overall
        self.num_subsets = num_subsets
        self.add_state("usage", torch.zeros(rows, num_experts, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("members", torch.zeros(rows, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("strict_correct", torch.zeros(rows, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("strict_total", torch.zeros(rows, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("any_correct", torch.zeros(rows, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("any_total", torch.zeros(rows, dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, assignment: Tensor, label: Tensor, multi: Tensor, predicted: Tensor | None) -> None:
        num_experts = self.usage.shape[1]
        chosen = torch.nn.functional.one_hot(assignment, num_experts).double()  # [B, E]
        membership = torch.cat([torch.ones_like(multi[:, :1]), multi], dim=1).double()  # [B, S+1]
        self.usage += membership.T @ chosen
        self.members += membership.sum(0)
        if predicted is None:
            return
        target_rows = torch.nn.functional.one_hot(label, self.num_subsets).double()
        target_rows = torch.cat([torch.ones_like(target_rows[:, :1]), target_rows], dim=1)
        strict = (predicted == label).double()
        any_hit = multi.gather(1, predicted.view(-1, 1)).double().view(-1)
        self.strict_correct += target_rows.T @ strict
        self.strict_total += target_rows.sum(0)
        self.any_correct += membership.T @ any_hit
        self.any_total += membership.sum(0)

    def compute(self) -> dict[str, Tensor]:
        def ratio(num: Tensor, den: Tensor) -> Tensor:  # NaN where nothing was counted (written as null)
            return torch.where(den > 0, num / den.clamp_min(1), torch.full_like(num, float("nan")))

        return {
            "utilization": ratio(self.usage, self.members[:, None].expand_as(self.usage)),
            "strict": ratio(self.strict_correct, self.strict_total),
            "any": ratio(self.any_correct, self.any_total),
            "has_accuracy": self.strict_total[0] > 0,
            "num_samples": self.members[0],  # synced across processes, unlike the local state after compute()
        }


def _finite(values: list[float]) -> list[float | None]:
    return [None if v != v else v for v in values]  # NaN -> None


def metrics_dict(
    l2: Tensor,
    routing: dict[str, Tensor],
    expert_names: list[str],
    has_router_accuracy: bool,
    num_samples: int,
) -> dict[str, Any]:
    """The ``metrics.json`` object for one evaluation (keys documented in docs/configuration.md)."""
    l2_by_horizon = {h: float(v) for h, v in zip(HORIZONS, l2.tolist())}
    utilization = [_finite(row) for row in routing["utilization"].tolist()]
    result: dict[str, Any] = {
        "l2": l2_by_horizon,
        "l2_avg": float(sum(l2_by_horizon.values()) / len(l2_by_horizon)),
        "router_accuracy": None,
        "router_accuracy_any": None,
        "router_accuracy_per_subset": None,
        "router_accuracy_any_per_subset": None,
        "expert_utilization": dict(zip(expert_names, utilization[0])),
        "expert_utilization_per_subset": {
            subset: dict(zip(expert_names, row)) for subset, row in zip(SUBSETS, utilization[1:])
        },
        "num_samples": int(num_samples),
    }
    if has_router_accuracy:
        strict, any_hit = _finite(routing["strict"].tolist()), _finite(routing["any"].tolist())
        result["router_accuracy"] = strict[0]
        result["router_accuracy_any"] = any_hit[0]
        result["router_accuracy_per_subset"] = dict(zip(SUBSETS, strict[1:]))
        result["router_accuracy_any_per_subset"] = dict(zip(SUBSETS, any_hit[1:]))
    return result

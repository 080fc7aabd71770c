"""GEMINUS' training objective (paper Section III.E) as weighted terms.

    L_total = l_Global * L_Global + l_Adaptive * L_Adaptive + l_scenario * L_scenario + l_speed * L_speed
              (+ l_balance * L_balance for the vanilla top-k gate)

The router's auxiliary terms (L_scenario, L_balance, a plugin's own) are weighted by the router's own config
(``model.router.scenario_weight``, ``model.router.balance_weight``: see moedrive.models.routers); the weights
here (``loss:`` in the config) are the terms every variant shares.

    L_Global   : every dense expert (the Global Expert) on every sample
    L_Adaptive : for each sample, only the expert(s) it was routed to (gate-scaled trajectory for top-k)
    each expert term = l_traj * L1(waypoints) + l_F * MSE(feature, teacher) + l_V * MSE(value, teacher),
    the distillation parts only when the batch carries teacher targets.

A variant is a configuration: a router with no dense experts has no L_Global, a router without labels no
L_scenario. Nothing here knows which ablation it trains.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import torch
import torch.nn.functional as F
from torch import Tensor

from moedrive.models.routers import Router, aux_loss_weight
from moedrive.types import (
    SCENARIO,
    SPEED,
    TEACHER_FEATURE,
    TEACHER_VALUE,
    WAYPOINTS,
    Batch,
    ExpertOutput,
    PolicyOutput,
)


@dataclass
class LossWeights:
    """Loss weights; defaults are the paper's (Section IV.A)."""

    traj: float = 1.0
    feature: float = 0.05
    value: float = 0.001
    global_expert: float = 1.0
    adaptive: float = 1.0
    speed: float = 0.05
    speed_scale: float = 12.0
    """The speed head predicts speed / speed_scale (TCP)."""

    @classmethod
    def from_dict(cls, values: dict | None) -> LossWeights:
        values = dict(values or {})
        for key, (field, default) in ROUTER_OWNED.items():
            if key not in values:
                continue
            value = values.pop(key)
            if float(value) != default:  # the paper default given as a loss key changes nothing: accepted
                raise ValueError(
                    f"loss.{key}={value}: this weight belongs to the router now; set model.router.{field}={value}"
                )
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown loss weight(s) {unknown}; known: {sorted(known)}")
        return cls(**values)

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


ROUTER_OWNED: dict[str, tuple[str, float]] = {
    "scenario": ("scenario_weight", 1.0),
    "balance": ("balance_weight", 0.01),
}
"""``loss:`` keys whose weight the router's config owns: ``loss key -> (router field, paper default)``; any value
but the default is refused, naming the router field."""


def expert_terms(
    out: ExpertOutput, batch: Batch, weights: LossWeights, waypoints: Tensor | None = None
) -> dict[str, Tensor]:
    """Trajectory (+ distillation) losses of one expert output; ``waypoints`` overrides the trajectory used."""
    predicted = out.waypoints if waypoints is None else waypoints
    terms = {"traj": F.l1_loss(predicted, batch[WAYPOINTS])}
    if TEACHER_FEATURE in batch and out.feature is not None:
        terms["feature"] = F.mse_loss(out.feature, batch[TEACHER_FEATURE])
    if TEACHER_VALUE in batch and out.value is not None:
        terms["value"] = F.mse_loss(out.value, batch[TEACHER_VALUE])
    return terms


def _weighted(terms: dict[str, Tensor], weights: LossWeights) -> Tensor:
    return sum(getattr(weights, name) * value for name, value in terms.items())  # type: ignore[return-value]


def compute_losses(
    output: PolicyOutput, batch: Batch, router: Router, weights: LossWeights
) -> dict[str, Tensor]:
    """All loss terms by name plus ``loss`` (the weighted total to back-propagate)."""
    logged: dict[str, Tensor] = {}
    total = torch.zeros((), device=output.waypoints.device)

    adaptive_terms = expert_terms(output.routed, batch, weights, waypoints=output.waypoints)
    adaptive = _weighted(adaptive_terms, weights)
    logged.update({f"adaptive/{k}": v for k, v in adaptive_terms.items()})
    logged["adaptive"] = adaptive
    total = total + weights.adaptive * adaptive

    if output.dense:
        global_loss = torch.zeros((), device=total.device)
        for out in output.dense.values():
            terms = expert_terms(out, batch, weights)
            global_loss = global_loss + _weighted(terms, weights)
            for k, v in terms.items():
                logged[f"global/{k}"] = logged.get(f"global/{k}", 0.0) + v
        logged["global"] = global_loss
        total = total + weights.global_expert * global_loss

    for name, value in router.losses(output.routing, batch.get(SCENARIO)).items():
        logged[name] = value
        total = total + aux_loss_weight(router, name) * value  # the router's config owns the weight

    if output.speed is not None and SPEED in batch:
        logged["speed"] = F.l1_loss(output.speed, batch[SPEED] / weights.speed_scale)
        total = total + weights.speed * logged["speed"]

    logged["loss"] = total
    return logged

"""A random-routing baseline router, registered in moedrive's router registry."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from moedrive.models.routers import Router
from moedrive.registry import register_router
from moedrive.types import RoutingDecision


@dataclass
class RandomRoutingConfig:
    num_experts: int = 5
    seed: int = 0
    """Seed of the routing generator at evaluation, so evaluations are reproducible."""


@register_router("random_routing", config=RandomRoutingConfig)
class RandomRouter(Router):
    """Each sample goes to a uniformly random expert: no learned gate, no auxiliary loss."""

    def __init__(self, config: RandomRoutingConfig, input_dim: int) -> None:
        super().__init__()
        self.config = config
        self.expert_names = [f"random_{i}" for i in range(config.num_experts)]

    def forward(self, feature: Tensor, scenario: Tensor | None = None) -> RoutingDecision:
        generator = None
        if not self.training:
            generator = torch.Generator(device="cpu").manual_seed(self.config.seed)
        assignment = torch.randint(0, self.config.num_experts, (feature.shape[0],), generator=generator)
        return RoutingDecision(assignment=assignment.to(feature.device))

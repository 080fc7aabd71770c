"""Routers: map the planner feature to a routing decision over an expert bank.

A router declares the names of the experts it routes to (the expert bank is built in that order), which of them
train on every sample (``dense_experts``: GEMINUS' Global Expert), and the auxiliary losses it adds.

==================  ==============================================================================================
``single``          one expert, no routing (SingleExpert)
``topk``            learned gate, top-k (1 by default), Switch load-balancing loss, output scaled by the gate
``scenario_aware``  cross-entropy to the sample's scenario subset; trains each sample on its label's expert
``dual_aware``      scenario-aware + uncertainty: U = H(p)/log N >= tau falls back to the Global Expert
==================  ==============================================================================================
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from moedrive.registry import register_router
from moedrive.scenarios import SUBSETS
from moedrive.types import RoutingDecision


class Router(nn.Module):
    """Base class of routers.

    Subclasses set ``expert_names`` and implement :meth:`forward`. ``scenario`` (the sample's single-label
    subset id) is given in training for routers that use labels.
    """

    expert_names: list[str]
    dense_experts: tuple[int, ...] = ()

    def forward(self, feature: Tensor, scenario: Tensor | None = None) -> RoutingDecision:
        raise NotImplementedError

    def losses(self, decision: RoutingDecision, scenario: Tensor | None) -> dict[str, Tensor]:
        """Auxiliary loss terms by name (weighted by the loss config's entry of the same name)."""
        return {}

    def predicted_scenario(self, decision: RoutingDecision) -> Tensor | None:
        """The scenario subset id the router believes in, for router accuracy; ``None`` if it has no such notion."""
        return None

    @property
    def num_experts(self) -> int:
        return len(self.expert_names)


def normalized_entropy(probs: Tensor) -> Tensor:
    """U(x) = H(p) / log N, in [0, 1]; 0 when the router is certain, 1 when p is uniform."""
    n = probs.shape[-1]
    if n < 2:
        return torch.zeros(probs.shape[:-1], device=probs.device, dtype=probs.dtype)
    entropy = -(probs * torch.log(probs.clamp_min(1e-12))).sum(-1)
    return entropy / math.log(n)


def mlp(in_dim: int, hidden: list[int], out_dim: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [nn.Linear(in_dim, width), nn.ReLU(inplace=True)]
        in_dim = width
    layers.append(nn.Linear(in_dim, out_dim))
    return nn.Sequential(*layers)


# ----------------------------------------------------------------------------------------------------------------
@dataclass
class SingleRouterConfig:
    expert_name: str = "global"


@register_router("single", config=SingleRouterConfig)
class SingleRouter(Router):
    """Every sample goes to the one expert."""

    def __init__(self, config: SingleRouterConfig, input_dim: int) -> None:
        super().__init__()
        self.config = config
        self.expert_names = [config.expert_name]

    def forward(self, feature: Tensor, scenario: Tensor | None = None) -> RoutingDecision:
        return RoutingDecision(
            assignment=torch.zeros(feature.shape[0], dtype=torch.long, device=feature.device)
        )


# ----------------------------------------------------------------------------------------------------------------
@dataclass
class TopKRouterConfig:
    num_experts: int = 5
    k: int = 1
    hidden: list[int] = field(default_factory=list)
    """Hidden widths of the gate MLP; empty = a linear gate as in Switch."""
    gate_scaling: str = "value"
    """``value``: scale the chosen expert's output by its gate probability (Switch); ``none``: weight 1."""
    name_prefix: str = "expert_"


@register_router("topk", config=TopKRouterConfig)
class TopKRouter(Router):
    """Vanilla learned gate with top-k selection and the Switch load-balancing loss E * sum_e f_e P_e."""

    def __init__(self, config: TopKRouterConfig, input_dim: int) -> None:
        super().__init__()
        if not 1 <= config.k <= config.num_experts:
            raise ValueError(f"topk router: k={config.k} must lie in [1, num_experts={config.num_experts}]")
        if config.gate_scaling not in ("value", "none"):
            raise ValueError(f"topk router: gate_scaling={config.gate_scaling!r}; use 'value' or 'none'")
        self.config = config
        self.expert_names = [f"{config.name_prefix}{i}" for i in range(config.num_experts)]
        self.gate = mlp(input_dim, list(config.hidden), config.num_experts)

    def forward(self, feature: Tensor, scenario: Tensor | None = None) -> RoutingDecision:
        logits = self.gate(feature)
        probs = logits.softmax(-1)
        top_p, top_i = probs.topk(self.config.k, dim=-1)
        if self.config.k > 1:  # renormalise among the chosen experts
            top_p = top_p / top_p.sum(-1, keepdim=True)
        gate = top_p if self.config.gate_scaling == "value" else torch.ones_like(top_p)
        return RoutingDecision(
            assignment=top_i[:, 0],
            gate=gate[:, 0],
            logits=logits,
            probs=probs,
            uncertainty=normalized_entropy(probs),
            topk_assignment=top_i if self.config.k > 1 else None,
            topk_gate=gate if self.config.k > 1 else None,
        )

    def losses(self, decision: RoutingDecision, scenario: Tensor | None) -> dict[str, Tensor]:
        assert decision.probs is not None
        n = self.config.num_experts
        dispatched = F.one_hot(decision.assignment, n).float().mean(0)  # f_e: fraction routed to e (top-1)
        mean_prob = decision.probs.mean(0)  # P_e
        return {"balance": n * (dispatched * mean_prob).sum()}


# ----------------------------------------------------------------------------------------------------------------
@dataclass
class ScenarioAwareRouterConfig:
    scenarios: list[str] = field(default_factory=lambda: list(SUBSETS))
    """Scene expert names, in subset-id order (label i routes to scenarios[i])."""
    hidden: list[int] = field(default_factory=lambda: [256])
    train_routing: str = "label"
    """How training samples are dispatched: ``label`` (to their subset's expert) or ``router`` (argmax)."""


class _ScenarioClassifier(Router):
    """Shared machinery: a scenario classifier over the scene experts, trained with cross-entropy."""

    scene_offset: int = 0  # index of the first scene expert in expert_names

    def _init_classifier(
        self, scenarios: list[str], hidden: list[int], input_dim: int, train_routing: str
    ) -> None:
        if train_routing not in ("label", "router"):
            raise ValueError(f"train_routing={train_routing!r}; use 'label' or 'router'")
        if len(scenarios) < 2:
            raise ValueError("a scenario-aware router needs at least two scene experts")
        self.num_scenarios = len(scenarios)
        self.train_routing = train_routing
        self.classifier = mlp(input_dim, list(hidden), len(scenarios))

    def _scores(self, feature: Tensor) -> tuple[Tensor, Tensor]:
        logits = self.classifier(feature)
        return logits, logits.softmax(-1)

    def _train_scene(self, probs: Tensor, scenario: Tensor | None) -> Tensor:
        if self.training and self.train_routing == "label":
            if scenario is None:
                raise ValueError(
                    f"{type(self).__name__} routes training samples by label: the batch needs 'scenario'"
                )
            return scenario
        return probs.argmax(-1)

    def losses(self, decision: RoutingDecision, scenario: Tensor | None) -> dict[str, Tensor]:
        if scenario is None or decision.logits is None:
            return {}
        return {"scenario": F.cross_entropy(decision.logits, scenario)}

    def predicted_scenario(self, decision: RoutingDecision) -> Tensor | None:
        return None if decision.probs is None else decision.probs.argmax(-1)


@register_router("scenario_aware", config=ScenarioAwareRouterConfig)
class ScenarioAwareRouter(_ScenarioClassifier):
    """ScenarioMoE: hard routing to the scene expert of the (predicted) subset."""

    def __init__(self, config: ScenarioAwareRouterConfig, input_dim: int) -> None:
        super().__init__()
        self.config = config
        self.expert_names = list(config.scenarios)
        self._init_classifier(list(config.scenarios), list(config.hidden), input_dim, config.train_routing)

    def forward(self, feature: Tensor, scenario: Tensor | None = None) -> RoutingDecision:
        logits, probs = self._scores(feature)
        scene = self._train_scene(probs, scenario)
        return RoutingDecision(
            assignment=scene, logits=logits, probs=probs, uncertainty=normalized_entropy(probs)
        )


@dataclass
class DualAwareRouterConfig:
    scenarios: list[str] = field(default_factory=lambda: list(SUBSETS))
    hidden: list[int] = field(default_factory=lambda: [256])
    tau: float = 0.5
    """Uncertainty threshold: U(x) >= tau routes to the Global Expert (inference)."""
    global_name: str = "global"
    train_routing: str = "label"


@register_router("dual_aware", config=DualAwareRouterConfig)
class DualAwareRouter(_ScenarioClassifier):
    """GEMINUS: scenario-aware routing with an uncertainty-aware fallback to a Global Expert.

    Expert order is ``[global, *scenarios]``. The Global Expert is dense (trained on every sample); in training a
    sample also trains its scene expert. At inference ``U(x) >= tau`` picks the Global Expert, else the argmax
    scene expert. ``tau`` is a plain attribute, so a test-time override needs no retraining.
    """

    scene_offset = 1
    dense_experts = (0,)

    def __init__(self, config: DualAwareRouterConfig, input_dim: int) -> None:
        super().__init__()
        self.config = config
        self.tau = float(config.tau)
        self.expert_names = [config.global_name, *config.scenarios]
        self._init_classifier(list(config.scenarios), list(config.hidden), input_dim, config.train_routing)

    def forward(self, feature: Tensor, scenario: Tensor | None = None) -> RoutingDecision:
        logits, probs = self._scores(feature)
        uncertainty = normalized_entropy(probs)
        if self.training:
            scene = self._train_scene(probs, scenario) + self.scene_offset
        else:
            scene = self.assign_for_tau(probs, self.tau, uncertainty)
        return RoutingDecision(assignment=scene, logits=logits, probs=probs, uncertainty=uncertainty)

    @staticmethod
    def assign_for_tau(probs: Tensor, tau: float, uncertainty: Tensor | None = None) -> Tensor:
        """The inference assignment for a threshold, from stored probabilities (the tau sweep's one pass).

        ``uncertainty`` (U of ``probs``) is reused when the caller already has it.
        """
        if uncertainty is None:
            uncertainty = normalized_entropy(probs)
        return torch.where(
            uncertainty >= tau, torch.zeros_like(uncertainty, dtype=torch.long), probs.argmax(-1) + 1
        )

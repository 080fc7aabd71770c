"""Routers: map the planner feature to a routing decision over an expert bank.

A router declares the names of the experts it routes to (the expert bank is built in that order), which of them
train on every sample (``dense_experts``: GEMINUS' Global Expert), and the auxiliary losses it adds.

==================  ==============================================================================================
``single``          one expert, no routing (SingleExpert)
``topk``            learned gate, top-k (1 by default), Switch load-balancing loss, output scaled by the gate
``scenario_aware``  cross-entropy to the sample's scenario subset; trains each sample on its label's expert
``dual_aware``      scenario-aware + uncertainty: U = H(p)/log N >= tau falls back to the Global Expert
==================  ==============================================================================================

A router owns the weights of the auxiliary losses it produces: term ``<name>`` from :meth:`Router.losses` is
weighted by its config's ``<name>_weight`` field (``balance_weight`` of ``topk``, ``scenario_weight`` of the
scenario routers), so a plugin router with a term of its own needs no ``loss:`` entry. A router that decides
with an uncertainty threshold implements :class:`ThresholdRouter` (``tau`` + ``assign_for_tau``), which the
module's metrics and the tau sweep use.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from moedrive.registry import register_router
from moedrive.subsets import SUBSETS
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
        """Auxiliary loss terms by name, each weighted by :meth:`loss_weight`."""
        return {}

    def loss_weight(self, name: str) -> float:
        """Weight of auxiliary term ``name``: the config's ``<name>_weight`` field, 1.0 when it has none."""
        return aux_loss_weight(self, name)

    def predicted_scenario(self, decision: RoutingDecision) -> Tensor | None:
        """The scenario subset id the router believes in, for router accuracy; ``None`` if it has no such notion."""
        return None

    @property
    def num_experts(self) -> int:
        return len(self.expert_names)


def aux_loss_weight(router: nn.Module, name: str) -> float:
    """Weight of a router's auxiliary term ``name``: ``router.config.<name>_weight``, else 1.0 (documented in
    docs/plugins.md). Works for routers that do not subclass :class:`Router` too."""
    method = getattr(type(router), "loss_weight", None)
    if method is not None and method is not Router.loss_weight:
        return float(router.loss_weight(name))  # type: ignore[operator]
    return float(getattr(getattr(router, "config", None), f"{name}_weight", 1.0))


@runtime_checkable
class ThresholdRouter(Protocol):
    """A router whose inference decision is a function of its probabilities and a threshold ``tau``.

    ``assign_for_tau(probs, tau)`` must reproduce the eval-mode ``assignment`` for any ``tau`` from stored
    probabilities (the tau sweep evaluates every threshold from one pass); ``tau`` is settable at test time.
    :class:`DualAwareRouter` is one; a plugin router is one by having both members (no subclassing needed).
    """

    tau: float

    def assign_for_tau(self, probs: Tensor, tau: float, uncertainty: Tensor | None = None) -> Tensor: ...


def router_tau(router: object) -> float | None:
    """The threshold of a :class:`ThresholdRouter`, None for any other router."""
    return float(router.tau) if isinstance(router, ThresholdRouter) else None


def check_tau(tau: float) -> float:
    tau = float(tau)
    if not tau >= 0.0:  # NaN fails too
        raise ValueError(
            f"model.router.tau={tau}: must be >= 0 (U(x) >= tau picks the Global Expert: 0 always does, "
            "a value above 1 never does)"
        )
    return tau


def _check_weight(key: str, value: float) -> None:
    if not float(value) >= 0.0:
        raise ValueError(f"model.router.{key}={value}: a loss weight must be >= 0")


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
    balance_weight: float = 0.01
    """Weight of the Switch load-balancing term ``balance`` (paper: 0.01)."""
    input_norm: str = "batch"
    """``batch`` (default): the gate reads the shared feature standardised per feature (a BatchNorm without affine
    terms); ``none``: as it is (the plain Switch gate). The shared features of driving frames are nearly parallel
    (mean pairwise cosine about 0.96 at initialisation), so a linear gate on them sends 85-100% of the frames to
    one expert from the first step, and the study's VanillaMoE collapsed onto one expert on every seed with
    ``none`` (docs/study.md, "Why VanillaMoE's gate collapses")."""

    def __post_init__(self) -> None:
        if not isinstance(self.num_experts, int) or self.num_experts < 1:
            raise ValueError(f"model.router.num_experts={self.num_experts!r}: must be an integer >= 1")
        if not 1 <= self.k <= self.num_experts:
            raise ValueError(f"model.router.k={self.k}: must lie in [1, num_experts={self.num_experts}]")
        if self.gate_scaling not in ("value", "none"):
            raise ValueError(f"model.router.gate_scaling={self.gate_scaling!r}: use 'value' or 'none'")
        if self.input_norm not in ("none", "batch"):
            raise ValueError(f"model.router.input_norm={self.input_norm!r}: use 'none' or 'batch'")
        _check_weight("balance_weight", self.balance_weight)


class _FeatureStandardiser(nn.BatchNorm1d):
    """Per-feature standardisation of the gate's input (a BatchNorm without affine terms) that also takes a
    training batch of one sample (a last partial batch): it is standardised with the running statistics."""

    def __init__(self, dim: int) -> None:
        super().__init__(dim, affine=False)

    def forward(self, feature: Tensor) -> Tensor:
        if self.training and feature.shape[0] < 2:
            return F.batch_norm(feature, self.running_mean, self.running_var, training=False, eps=self.eps)
        return super().forward(feature)


@register_router("topk", config=TopKRouterConfig)
class TopKRouter(Router):
    """Vanilla learned gate with top-k selection and the Switch load-balancing loss E * sum_e f_e P_e."""

    def __init__(self, config: TopKRouterConfig, input_dim: int) -> None:
        super().__init__()
        self.config = config
        self.expert_names = [f"{config.name_prefix}{i}" for i in range(config.num_experts)]
        self.gate = mlp(input_dim, list(config.hidden), config.num_experts)
        self.input_norm = _FeatureStandardiser(input_dim) if config.input_norm == "batch" else nn.Identity()

    def forward(self, feature: Tensor, scenario: Tensor | None = None) -> RoutingDecision:
        logits = self.gate(self.input_norm(feature))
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
    scenario_weight: float = 1.0
    """Weight of the scenario cross-entropy term ``scenario`` (paper: 1.0)."""
    detach_input: bool = False
    """``True``: the scenario classifier reads the shared feature detached (a stop-gradient), so the scenario
    cross-entropy trains the classifier only and the shared encoder learns from the waypoint losses alone (an
    ablation of the Global Expert's gap, docs/study.md; the paper trains the encoder with both: ``False``)."""

    def __post_init__(self) -> None:
        _check_scenario_config(self.scenarios, self.train_routing, self.scenario_weight)


def _check_scenario_config(scenarios: list[str], train_routing: str, weight: float) -> None:
    if train_routing not in ("label", "router"):
        raise ValueError(f"model.router.train_routing={train_routing!r}: use 'label' or 'router'")
    if len(scenarios) < 2:
        raise ValueError(f"model.router.scenarios={list(scenarios)!r}: a scenario router needs at least two")
    if len(set(scenarios)) != len(scenarios):
        raise ValueError(f"model.router.scenarios={list(scenarios)!r}: names must be unique")
    _check_weight("scenario_weight", weight)


class _ScenarioClassifier(Router):
    """Shared machinery: a scenario classifier over the scene experts, trained with cross-entropy."""

    scene_offset: int = 0  # index of the first scene expert in expert_names

    def _init_classifier(
        self,
        scenarios: list[str],
        hidden: list[int],
        input_dim: int,
        train_routing: str,
        detach_input: bool = False,
    ) -> None:
        if train_routing not in ("label", "router"):
            raise ValueError(f"train_routing={train_routing!r}; use 'label' or 'router'")
        if len(scenarios) < 2:
            raise ValueError("a scenario-aware router needs at least two scene experts")
        self.num_scenarios = len(scenarios)
        self.train_routing = train_routing
        self.detach_input = bool(detach_input)
        self.classifier = mlp(input_dim, list(hidden), len(scenarios))

    def _scores(self, feature: Tensor) -> tuple[Tensor, Tensor]:
        logits = self.classifier(feature.detach() if self.detach_input else feature)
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
        self._init_classifier(
            list(config.scenarios), list(config.hidden), input_dim, config.train_routing, config.detach_input
        )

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
    """Uncertainty threshold: U(x) >= tau routes to the Global Expert (inference). Must be >= 0; 0 sends every
    sample to the Global Expert, any value above 1 none (U lies in [0, 1])."""
    global_name: str = "global"
    train_routing: str = "label"
    scenario_weight: float = 1.0
    """Weight of the scenario cross-entropy term ``scenario`` (paper: 1.0)."""
    detach_input: bool = False
    """``True``: the scenario classifier reads the shared feature detached (a stop-gradient), so the scenario
    cross-entropy trains the classifier only and the shared encoder learns from the waypoint losses alone (an
    ablation of the Global Expert's gap, docs/study.md; the paper trains the encoder with both: ``False``)."""

    def __post_init__(self) -> None:
        check_tau(self.tau)
        _check_scenario_config(self.scenarios, self.train_routing, self.scenario_weight)
        if self.global_name in self.scenarios:
            raise ValueError(f"model.router.global_name={self.global_name!r}: also a scene expert's name")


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
        self.tau = config.tau
        self.expert_names = [config.global_name, *config.scenarios]
        self._init_classifier(
            list(config.scenarios), list(config.hidden), input_dim, config.train_routing, config.detach_input
        )

    @property
    def tau(self) -> float:
        return self._tau

    @tau.setter
    def tau(self, value: float) -> None:  # a test-time override is checked like the config's value
        self._tau = check_tau(value)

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


# ----------------------------------------------------------------------------------------------------------------
class ForcedRouter(Router):
    """Every sample to one expert, with weight one: a diagnosis (``moedrive drive --force-expert NAME``).

    The wrapped router still runs, so its probabilities and U(x) stay in the decision for the record; only its
    choice is replaced (and a top-k gate's weight, which would scale the expert's trajectory). A vanilla top-k
    expert is therefore driven as it decodes, unscaled.
    """

    def __init__(self, router: Router, name: str) -> None:
        super().__init__()
        if name not in router.expert_names:
            raise ValueError(f"no expert {name!r}: the model's experts are {', '.join(router.expert_names)}")
        self.router = router
        self.expert_names = list(router.expert_names)
        self.dense_experts = router.dense_experts
        self.index = self.expert_names.index(name)

    def forward(self, feature: Tensor, scenario: Tensor | None = None) -> RoutingDecision:
        decision = self.router(feature, scenario)
        return RoutingDecision(
            assignment=torch.full_like(decision.assignment, self.index),
            logits=decision.logits,
            probs=decision.probs,
            uncertainty=decision.uncertainty,
        )

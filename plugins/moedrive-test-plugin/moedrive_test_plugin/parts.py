"""A dataset and a router registered from outside moedrive, the way any plugin would."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor
from torch.utils.data import Dataset

from moedrive.data.synthetic import SyntheticConfig, SyntheticDrivingDataset
from moedrive.models.routers import Router, normalized_entropy
from moedrive.registry import register_dataset, register_router
from moedrive.subsets import SUBSETS
from moedrive.types import RoutingDecision


@dataclass
class ScenarioSubsetConfig:
    scenarios: list[str] = field(default_factory=lambda: ["merging", "give_way"])
    """GEMINUS subsets to keep (by a sample's single label)."""
    num_samples: dict[str, int] = field(default_factory=lambda: {"train": 200, "val": 100, "test": 100})
    """Synthetic samples generated per split *before* the filter."""
    image_size: list[int] = field(default_factory=lambda: [32, 64])
    seed: int = 0


class ScenarioSubset(Dataset):
    """The synthetic samples whose scenario label is one of ``config.scenarios``."""

    def __init__(self, config: ScenarioSubsetConfig, split: str) -> None:
        unknown = sorted(set(config.scenarios) - set(SUBSETS))
        if unknown:
            raise ValueError(f"scenario_subset: unknown scenario(s) {unknown}; known: {list(SUBSETS)}")
        base = SyntheticDrivingDataset(
            SyntheticConfig(
                num_samples=dict(config.num_samples), image_size=list(config.image_size), seed=config.seed
            ),
            split,
        )
        keep = torch.tensor([SUBSETS.index(s) for s in config.scenarios])
        self.base = base
        self.indices = torch.nonzero(torch.isin(base.scenario, keep)).flatten().tolist()

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, k: int) -> dict[str, Tensor]:
        return self.base[self.indices[k]]


register_dataset("scenario_subset", config=ScenarioSubsetConfig)(ScenarioSubset)


@dataclass
class EntropyGateConfig:
    num_experts: int = 3
    entropy_weight: float = 0.1
    """Weight of the ``entropy`` auxiliary loss (moedrive weights a router's term ``<name>`` by its config's
    ``<name>_weight``)."""


@register_router("entropy_gate", config=EntropyGateConfig)
class EntropyGate(Router):
    """A linear top-1 gate; its auxiliary loss is the mean normalised entropy of the gate distribution."""

    def __init__(self, config: EntropyGateConfig, input_dim: int) -> None:
        super().__init__()
        if config.entropy_weight < 0:
            raise ValueError(f"model.router.entropy_weight={config.entropy_weight}: must be >= 0")
        self.config = config
        self.expert_names = [f"gate_{i}" for i in range(config.num_experts)]
        self.gate = torch.nn.Linear(input_dim, config.num_experts)

    def forward(self, feature: Tensor, scenario: Tensor | None = None) -> RoutingDecision:
        logits = self.gate(feature)
        probs = logits.softmax(-1)
        return RoutingDecision(assignment=probs.argmax(-1), logits=logits, probs=probs)

    def losses(self, decision: RoutingDecision, scenario: Tensor | None) -> dict[str, Tensor]:
        assert decision.probs is not None
        return {"entropy": normalized_entropy(decision.probs).mean()}

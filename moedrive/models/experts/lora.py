"""GEMINUS-LoRA: one shared TCP planner plus a rank-r LoRA adapter per (non-base) expert on each of its layers.

The paper's outlook (Section V): replace the experts with LoRA modules on one planner. The unadapted shared
planner is the Global Expert when the router has an expert named ``base_expert``; every other expert is that
planner with its adapters (``B`` starts at zero, so every expert starts equal to the shared planner). In the
paper layout (``model/join=per_expert``) the adapters sit on the join MLP too; with the shared join
(``model/join=shared``, the ``geminus_lora`` default) they adapt the GRU decoder and heads only.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from moedrive.models.experts.gru import GRUExpertConfig, PlannerBank
from moedrive.models.experts.layers import LoRALinear
from moedrive.registry import register_expert


@dataclass
class LoRAExpertConfig(GRUExpertConfig):
    rank: int = 8
    alpha: float = 16.0
    base_expert: str | None = "global"
    """Expert that uses the shared planner without an adapter (GEMINUS-LoRA's Global Expert). If the router has no
    expert of that name, every expert gets an adapter."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if not isinstance(self.rank, int) or self.rank < 1:
            raise ValueError(f"model.experts.rank={self.rank!r}: must be an integer >= 1")


@register_expert("lora", config=LoRAExpertConfig)
class LoRAExpertBank(PlannerBank):
    """One shared TCP planner built from Linear layers with a LoRA adapter per (non-base) expert."""

    def __init__(self, config: LoRAExpertConfig, names: list[str], input_dim: int) -> None:
        slots, next_slot = [], 0
        for name in names:
            if name == config.base_expert:
                slots.append(-1)
            else:
                slots.append(next_slot)
                next_slot += 1
        self._slot_of_expert = torch.tensor(slots, dtype=torch.long)
        super().__init__(config, names, input_dim)

    def make_layer(self, in_dim: int, out_dim: int, init_bound: float | None = None) -> LoRALinear:
        cfg = self.config
        assert isinstance(cfg, LoRAExpertConfig)
        return LoRALinear(self._slot_of_expert, in_dim, out_dim, cfg.rank, cfg.alpha, init_bound)

    def parameter_counts(self) -> tuple[dict[str, int], int]:
        """The base expert is the shared planner; an adapted expert counts its adapters (one slot per layer).

        Without a base expert the shared planner is reported apart (the second value)."""
        layers = [m for m in self.modules() if isinstance(m, LoRALinear)]
        shared = sum(layer.weight.numel() + layer.bias.numel() for layer in layers)
        slots = [int(s) for s in self._slot_of_expert.tolist()]
        adapter = sum(layer.lora_a[0].numel() + layer.lora_b[0].numel() for layer in layers)
        counts = {name: (shared if slot < 0 else adapter) for name, slot in zip(self.names, slots)}
        # an unused adapter slot exists only in a bank where every expert is the base (kept for shape's sake)
        unused = sum(p.numel() for p in self.parameters()) - shared - adapter * sum(s >= 0 for s in slots)
        return counts, (0 if any(s < 0 for s in slots) else shared) + unused

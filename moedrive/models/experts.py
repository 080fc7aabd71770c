"""Expert banks: the trajectory decoders a router dispatches to.

An expert bank holds every expert of a policy with their weights stacked along a leading expert dimension, so
that routing is a gather, not a Python loop over experts:

- ``bank(feature, target_point, index)`` runs, for each sample ``b``, only expert ``index[b]`` (hard routing: a
  batch of one costs one decoder, whatever the number of experts; no host synchronisation);
- ``bank(feature, target_point, None)`` runs every expert on every sample (analysis, the tau sweep, Fig. 6).

Each expert is TCP's trajectory branch: a value head and a feature head on the planner feature (distillation
targets) and an autoregressive GRU cell decoding K cumulative waypoints:
``h0 = feature; x0 = 0; h = GRU(cat(x, target_point), h); x = x + Linear(h)``.

Two banks are registered: ``gru`` (independent experts) and ``lora`` (one shared decoder plus rank-r LoRA adapters
per expert; the unadapted shared decoder is the Global Expert when the router has one).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from moedrive.registry import register_expert
from moedrive.types import NUM_WAYPOINTS, TEACHER_FEATURE_DIM, ExpertOutput

# ---------------------------------------------------------------------------------------------------------------
# Stacked layers. Each supports three applications:
#   all(x [B, in])            -> [E, B, out]  every expert on shared inputs
#   all(x [E, B, in])         -> [E, B, out]  every expert on its own inputs
#   select(x [B, in], gathered) -> [B, out]   each sample through its own expert (weights gathered once)


class StackedLinear(nn.Module):
    """``E`` independent ``Linear(in_dim, out_dim)`` layers with weights ``[E, out, in]``."""

    def __init__(self, num_experts: int, in_dim: int, out_dim: int, init_bound: float | None = None) -> None:
        super().__init__()
        self.in_dim, self.out_dim = in_dim, out_dim
        self.weight = nn.Parameter(torch.empty(num_experts, out_dim, in_dim))
        self.bias = nn.Parameter(torch.empty(num_experts, out_dim))
        bound = init_bound if init_bound is not None else 1.0 / math.sqrt(in_dim)  # nn.Linear's default range
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def all(self, x: Tensor) -> Tensor:
        if x.dim() == 2:
            return torch.einsum("bi,eoi->ebo", x, self.weight) + self.bias[:, None, :]
        return torch.baddbmm(self.bias[:, None, :], x, self.weight.transpose(1, 2))

    def gather(self, index: Tensor) -> tuple[Tensor, Tensor]:
        return self.weight[index], self.bias[index]

    def select(self, x: Tensor, gathered: tuple[Tensor, Tensor]) -> Tensor:
        weight, bias = gathered
        return torch.baddbmm(bias[:, :, None], weight, x[:, :, None])[:, :, 0]

    def expert(self, x: Tensor, e: int) -> Tensor:
        return F.linear(x, self.weight[e], self.bias[e])


class LoRALinear(nn.Module):
    """One shared ``Linear`` plus a rank-``r`` adapter ``(alpha / r) B_e A_e`` for each adapted expert.

    ``slot_of_expert[e]`` is the adapter slot of expert ``e``, or -1 for the expert that uses the shared layer
    unadapted (the Global Expert). ``B`` starts at zero, so every expert starts equal to the shared decoder.
    """

    def __init__(
        self,
        slot_of_expert: Tensor,
        in_dim: int,
        out_dim: int,
        rank: int,
        alpha: float,
        init_bound: float | None = None,
    ) -> None:
        super().__init__()
        self.in_dim, self.out_dim = in_dim, out_dim
        num_slots = int((slot_of_expert >= 0).sum())
        self.register_buffer("slot_of_expert", slot_of_expert.clamp_min(0), persistent=False)
        self.register_buffer("adapted", (slot_of_expert >= 0).float(), persistent=False)
        self.scale = alpha / rank
        self.weight = nn.Parameter(torch.empty(out_dim, in_dim))
        self.bias = nn.Parameter(torch.empty(out_dim))
        bound = init_bound if init_bound is not None else 1.0 / math.sqrt(in_dim)
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)
        self.lora_a = nn.Parameter(torch.empty(max(num_slots, 1), rank, in_dim))
        self.lora_b = nn.Parameter(torch.zeros(max(num_slots, 1), out_dim, rank))
        nn.init.kaiming_uniform_(self.lora_a, a=math.sqrt(5))

    def _adapters(self) -> tuple[Tensor, Tensor]:
        slots = self.slot_of_expert
        mask = (self.adapted * self.scale)[:, None, None]
        return self.lora_a[slots], self.lora_b[slots] * mask  # [E, r, in], [E, out, r]

    def all(self, x: Tensor) -> Tensor:
        a, b = self._adapters()
        if x.dim() == 2:
            base = F.linear(x, self.weight, self.bias)[None]
            return base + torch.einsum("bi,eri,eor->ebo", x, a, b)
        return F.linear(x, self.weight, self.bias) + torch.bmm(
            torch.bmm(x, a.transpose(1, 2)), b.transpose(1, 2)
        )

    def gather(self, index: Tensor) -> tuple[Tensor, Tensor]:
        a, b = self._adapters()
        return a[index], b[index]

    def select(self, x: Tensor, gathered: tuple[Tensor, Tensor]) -> Tensor:
        a, b = gathered  # [B, r, in], [B, out, r]
        low_rank = torch.bmm(a, x[:, :, None])
        return F.linear(x, self.weight, self.bias) + torch.bmm(b, low_rank)[:, :, 0]

    def expert(self, x: Tensor, e: int) -> Tensor:
        base = F.linear(x, self.weight, self.bias)
        if not bool(self.adapted[e]):
            return base
        slot = int(self.slot_of_expert[e])
        return base + self.scale * F.linear(F.linear(x, self.lora_a[slot]), self.lora_b[slot])


BankLayer = StackedLinear | LoRALinear

# ---------------------------------------------------------------------------------------------------------------


@dataclass
class GRUExpertConfig:
    hidden: int = 256
    """GRU hidden size; h0 is the planner feature, so it must equal the policy's planner dimension."""
    num_waypoints: int = NUM_WAYPOINTS
    value_head: bool = True
    feature_head: bool = True
    feature_dim: int = TEACHER_FEATURE_DIM
    value_hidden: int = 256
    dropout: float = 0.5
    dispatch: str = "auto"
    """How routed samples reach their experts: ``gather`` (per-sample weights, no host sync; best at batch 1),
    ``grouped`` (samples sorted by expert, one dense matmul per expert; best for batches), ``auto`` (gather for a
    single sample, grouped otherwise)."""


DISPATCH_MODES = ("auto", "gather", "grouped")


class ExpertBank(nn.Module):
    """Base of expert banks: TCP trajectory branches, one per expert name, built from bank layers."""

    def __init__(self, config: GRUExpertConfig, names: list[str], input_dim: int) -> None:
        super().__init__()
        if input_dim != config.hidden:
            raise ValueError(
                f"expert GRU hidden size {config.hidden} must equal the planner feature size {input_dim} (h0 = feature)"
            )
        if config.dispatch not in DISPATCH_MODES:
            raise ValueError(f"experts.dispatch={config.dispatch!r}; use one of {DISPATCH_MODES}")
        self.config = config
        self.names = list(names)
        hidden = config.hidden
        gru_bound = 1.0 / math.sqrt(hidden)  # nn.GRUCell's initialisation range
        self.gru_ih = self.make_layer(4, 3 * hidden, gru_bound)
        self.gru_hh = self.make_layer(hidden, 3 * hidden, gru_bound)
        self.output = self.make_layer(hidden, 2)
        if config.value_head:
            self.value_1 = self.make_layer(hidden, config.value_hidden)
            self.value_2 = self.make_layer(config.value_hidden, config.value_hidden)
            self.value_3 = self.make_layer(config.value_hidden, 1)
        if config.feature_head:
            self.feature_out = self.make_layer(hidden, config.feature_dim)

    @property
    def num_experts(self) -> int:
        return len(self.names)

    def make_layer(self, in_dim: int, out_dim: int, init_bound: float | None = None) -> BankLayer:
        raise NotImplementedError

    def forward(self, feature: Tensor, target_point: Tensor, index: Tensor | None = None) -> ExpertOutput:
        """Decode with expert ``index[b]`` for sample ``b``, or with every expert when ``index`` is None."""
        if index is None:
            target = target_point.expand(self.num_experts, *target_point.shape)
            return self._decode(feature, target, lambda layer, x: layer.all(x))
        index = index.to(torch.long)
        dispatch = self.config.dispatch
        if dispatch == "auto":
            dispatch = "gather" if index.shape[0] == 1 or self.num_experts == 1 else "grouped"
        if dispatch == "grouped":
            return self._grouped(feature, target_point, index)
        cache: dict[int, tuple[Tensor, Tensor]] = {}

        def apply(layer: BankLayer, x: Tensor) -> Tensor:
            key = id(layer)
            if key not in cache:  # gather each layer's weights once per forward, not once per GRU step
                cache[key] = layer.gather(index)
            return layer.select(x, cache[key])

        return self._decode(feature, target_point, apply)

    def _grouped(self, feature: Tensor, target_point: Tensor, index: Tensor) -> ExpertOutput:
        """Sort samples by expert and run each expert once on its contiguous group (one host sync per batch)."""
        order = torch.argsort(index, stable=True)
        counts = torch.bincount(index, minlength=self.num_experts).tolist()
        feature, target_point = feature[order], target_point[order]
        parts: list[ExpertOutput] = []
        start = 0
        for expert, count in enumerate(counts):
            if count == 0:
                continue
            rows = slice(start, start + count)
            start += count
            parts.append(
                self._decode(feature[rows], target_point[rows], lambda layer, x, e=expert: layer.expert(x, e))
            )
        inverse = torch.empty_like(order)
        inverse[order] = torch.arange(order.numel(), device=order.device)

        def merge(values: list[Tensor | None]) -> Tensor | None:
            if values[0] is None:
                return None
            return torch.cat(values, dim=0)[inverse]  # type: ignore[arg-type]

        return ExpertOutput(
            waypoints=merge([p.waypoints for p in parts]),  # type: ignore[arg-type]
            value=merge([p.value for p in parts]),
            feature=merge([p.feature for p in parts]),
        )

    def _decode(
        self, feature: Tensor, target: Tensor, apply: Callable[[BankLayer, Tensor], Tensor]
    ) -> ExpertOutput:
        cfg = self.config
        h = apply(
            self.gru_hh, feature
        )  # first hidden projection; also fixes the output shape ([B] or [E, B])
        h_state = feature.expand(*h.shape[:-1], feature.shape[-1]) if h.dim() == 3 else feature
        x = h_state.new_zeros(*h_state.shape[:-1], 2)
        waypoints = []
        gh = h
        for step in range(cfg.num_waypoints):
            if step > 0:
                gh = apply(self.gru_hh, h_state)
            gi = apply(self.gru_ih, torch.cat([x, target], dim=-1))
            i_r, i_z, i_n = gi.chunk(3, dim=-1)
            h_r, h_z, h_n = gh.chunk(3, dim=-1)
            reset = torch.sigmoid(i_r + h_r)
            update = torch.sigmoid(i_z + h_z)
            new = torch.tanh(i_n + reset * h_n)
            h_state = (1 - update) * new + update * h_state
            x = x + apply(self.output, h_state)
            waypoints.append(x)
        out = ExpertOutput(waypoints=torch.stack(waypoints, dim=-2))
        if cfg.value_head:
            v = F.relu(apply(self.value_1, feature))
            v = F.relu(F.dropout(apply(self.value_2, v), cfg.dropout, self.training))
            out.value = apply(self.value_3, v)
        if cfg.feature_head:
            out.feature = F.relu(apply(self.feature_out, feature))
        return out


@register_expert("gru", config=GRUExpertConfig)
class GRUExpertBank(ExpertBank):
    """Independent TCP GRU decoders, one per expert (weights stacked)."""

    def make_layer(self, in_dim: int, out_dim: int, init_bound: float | None = None) -> StackedLinear:
        return StackedLinear(self.num_experts, in_dim, out_dim, init_bound)


@dataclass
class LoRAExpertConfig(GRUExpertConfig):
    rank: int = 8
    alpha: float = 16.0
    base_expert: str | None = "global"
    """Expert that uses the shared decoder without an adapter (GEMINUS-LoRA's Global Expert). If the router has no
    expert of that name, every expert gets an adapter."""


@register_expert("lora", config=LoRAExpertConfig)
class LoRAExpertBank(ExpertBank):
    """One shared TCP decoder built from Linear layers with a LoRA adapter per (non-base) expert."""

    def __init__(self, config: LoRAExpertConfig, names: list[str], input_dim: int) -> None:
        if config.rank < 1:
            raise ValueError(f"lora experts: rank must be >= 1, got {config.rank}")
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

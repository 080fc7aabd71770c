"""TCP's trajectory planner as an expert: (the join MLP) + GRU waypoint decoder + value / feature heads.

One expert computes, for the policy feature ``x`` it is given (F, or the shared join's output)::

    j  = ReLU(Linear(... ReLU(Linear(x))))          the expert's own join, ``join`` widths (may be empty: j = x)
    h0 = j;  w0 = 0;  h = GRUCell(cat(w, target_point), h);  w = w + Linear(h)      K cumulative waypoints
    value   = Linear(ReLU(Dropout(Linear(ReLU(Linear(j))))))                          (distillation target)
    feature = ReLU(Linear(j))                                                          (distillation target)

With ``join: [512, 512, 256]`` on F (1128-d) this is exactly TCP's trajectory branch, 1,700,355 parameters per
expert (the paper layout, ``model/join=per_expert``); with an empty ``join`` the policy's shared join feeds every
expert (``model/join=shared``, 728,323 parameters per expert). The layers are bank layers, so every dispatch
scheme applies to the join as to the GRU: an unchosen expert's join weights are never read either.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from moedrive.models.experts.dispatch import Apply, ExpertBank, check_dispatch
from moedrive.models.experts.layers import BankLayer, StackedLinear, WeightViews
from moedrive.registry import register_expert
from moedrive.types import NUM_WAYPOINTS, TEACHER_FEATURE_DIM, ExpertOutput


@dataclass
class GRUExpertConfig:
    join: list[int] = field(default_factory=list)
    """Widths of the expert's own join MLP (each Linear followed by ReLU, as TCP). The paper layout gives each
    expert ``[512, 512, 256]`` on F (``model/join=per_expert``); empty: the expert takes the policy's feature as
    its planner feature (``model/join=shared``)."""
    hidden: int = 256
    """GRU hidden size; h0 is the planner feature, so it must equal the last ``join`` width (or the policy's
    feature size when ``join`` is empty)."""
    num_waypoints: int = NUM_WAYPOINTS
    value_head: bool = True
    feature_head: bool = True
    feature_dim: int = TEACHER_FEATURE_DIM
    value_hidden: int = 256
    dropout: float = 0.5
    dispatch: str = "auto"
    """How routed samples reach their experts: ``gather`` (per-sample weights, no host sync), ``grouped``
    (samples sorted by expert, each present expert once on its rows), ``segment`` (sorted, one segmented matmul
    per layer), ``auto`` (the measured choice; see :mod:`moedrive.models.experts.dispatch`)."""

    def __post_init__(self) -> None:
        validate_planner_config(self)


def validate_planner_config(cfg: GRUExpertConfig) -> None:
    """Value checks of an expert config; errors name the key (``model.experts.<field>``)."""
    for key in ("num_waypoints", "hidden", "feature_dim", "value_hidden"):
        value = getattr(cfg, key)
        if not isinstance(value, int) or value <= 0:
            raise ValueError(f"model.experts.{key}={value!r}: must be a positive integer")
    if any(not isinstance(w, int) or w <= 0 for w in cfg.join):
        raise ValueError(f"model.experts.join={list(cfg.join)!r}: widths must be positive integers")
    if not 0.0 <= cfg.dropout < 1.0:
        raise ValueError(f"model.experts.dropout={cfg.dropout!r}: must lie in [0, 1)")
    check_dispatch(cfg.dispatch)


def planner_feature_dim(cfg: GRUExpertConfig, input_dim: int) -> int:
    """Size of the planner feature (h0) an expert of ``cfg`` computes from an input of ``input_dim``."""
    return int(cfg.join[-1]) if cfg.join else int(input_dim)


def check_planner_dims(cfg: GRUExpertConfig, input_dim: int) -> None:
    planner = planner_feature_dim(cfg, input_dim)
    if cfg.hidden != planner:
        source = "the last width of model.experts.join" if cfg.join else "the policy feature (model.join)"
        raise ValueError(
            f"model.experts.hidden={cfg.hidden}: must equal the planner feature size {planner} ({source}; "
            "h0 = planner feature)"
        )


class PlannerBank(ExpertBank):
    """Base of TCP-planner banks: one trajectory planner per expert name, built from bank layers.

    A subclass picks the layer form with :meth:`make_layer` (``gru``: stacked, ``lora``: shared + adapters) and
    inherits the planner and every dispatch scheme. Constructor ``(config, names, input_dim)``: the registry's
    expert contract (docs/plugins.md).
    """

    def __init__(self, config: GRUExpertConfig, names: list[str], input_dim: int) -> None:
        super().__init__(names)
        check_planner_dims(config, input_dim)
        self.config = config
        self.input_dim = int(input_dim)
        widths = [self.input_dim, *config.join]
        self.join = nn.ModuleList(self.make_layer(a, b) for a, b in zip(widths[:-1], widths[1:]))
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

    def make_layer(self, in_dim: int, out_dim: int, init_bound: float | None = None) -> BankLayer:
        raise NotImplementedError

    def _join(self, feature: Tensor, apply: Apply) -> Tensor:
        for layer in self.join:
            feature = F.relu(apply(layer, feature))
        return feature

    def decode_expert(self, feature: Tensor, target: Tensor, e: int, views: WeightViews) -> ExpertOutput:
        """Expert ``e``'s own weights on rows that all belong to it.

        When the expert has plain GRU weights the recurrence is ``torch.gru_cell`` (one op per step, exactly
        ``nn.GRUCell``); a LoRA-adapted expert keeps its low-rank form.
        """
        ih, hh = self.gru_ih.dense_weights(e, views), self.gru_hh.dense_weights(e, views)
        if ih is None or hh is None:
            return super().decode_expert(feature, target, e, views)

        def apply(layer: BankLayer, x: Tensor) -> Tensor:
            return layer.expert_fn(e, views)(x)

        cfg = self.config
        feature = self._join(feature, apply)
        output = self.output.expert_fn(e, views)
        h = feature
        x = feature.new_zeros(feature.shape[0], 2)
        waypoints = []
        for _ in range(cfg.num_waypoints):
            h = torch.gru_cell(torch.cat([x, target], dim=-1), h, ih[0], hh[0], ih[1], hh[1])
            x = x + output(h)
            waypoints.append(x)
        out = ExpertOutput(waypoints=torch.stack(waypoints, dim=-2))
        self._heads(out, feature, apply)
        return out

    def _heads(self, out: ExpertOutput, feature: Tensor, apply: Apply) -> None:
        cfg = self.config
        if cfg.value_head:
            v = F.relu(apply(self.value_1, feature))
            v = F.relu(F.dropout(apply(self.value_2, v), cfg.dropout, self.training))
            out.value = apply(self.value_3, v)
        if cfg.feature_head:
            out.feature = F.relu(apply(self.feature_out, feature))

    def decode(self, feature: Tensor, target: Tensor, apply: Apply) -> ExpertOutput:
        """The join and the GRU recurrence written out, for layers applied through ``apply``."""
        cfg = self.config
        feature = self._join(feature, apply)  # [B, D], or [E, B, D] once an all-experts layer has run
        h = apply(
            self.gru_hh, feature
        )  # first hidden projection; also fixes the output shape ([B] or [E, B])
        h_state = feature.expand(*h.shape[:-1], feature.shape[-1]) if h.dim() > feature.dim() else feature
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
        self._heads(out, feature, apply)
        return out


@register_expert("gru", config=GRUExpertConfig)
class GRUExpertBank(PlannerBank):
    """Independent TCP trajectory planners, one per expert (weights stacked)."""

    def make_layer(self, in_dim: int, out_dim: int, init_bound: float | None = None) -> StackedLinear:
        return StackedLinear(self.num_experts, in_dim, out_dim, init_bound)

    def parameter_counts(self) -> tuple[dict[str, int], int]:
        total = sum(p.numel() for p in self.parameters())
        each = total // self.num_experts  # every parameter is stacked [E, ...]
        return {name: each for name in self.names}, 0

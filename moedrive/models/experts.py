"""Expert banks: the trajectory decoders a router dispatches to.

An expert bank holds every expert of a policy with their weights stacked along a leading expert dimension
(``weight [E, out, in]``, ``bias [E, out]``):

- ``bank(feature, target_point, index)`` runs, for each sample ``b``, only expert ``index[b]``: unchosen experts
  do no work (a batch of one costs one decoder, whatever the number of experts);
- ``bank(feature, target_point, e)`` with a Python ``int`` runs expert ``e`` on every sample (GEMINUS' dense
  Global Expert in training): plain ``F.linear`` on that expert's weights, no gather, no sort;
- ``bank(feature, target_point, None)`` runs every expert on every sample (analysis, the tau sweep, Fig. 6).

Each expert is TCP's trajectory branch: a value head and a feature head on the planner feature (distillation
targets) and an autoregressive GRU cell decoding K cumulative waypoints:
``h0 = feature; x0 = 0; h = GRU(cat(x, target_point), h); x = x + Linear(h)``.

Dispatch (``experts.dispatch``), i.e. how routed samples reach their experts:

============  =================================================================================================
``gather``    per-sample gathered weights + ``bmm``; no host synchronisation (the CUDA batch-of-one path)
``grouped``   samples sorted by expert, each present expert runs once on its contiguous rows with its own
              weights (``F.linear`` / ``torch.gru_cell`` on views); one host sync per batch (the group sizes)
``padded``    samples sorted into a ``[present experts, max group, ...]`` layout, one ``bmm`` per layer over
              the present experts' stacked weights (padding rows are wasted work); one host sync per batch
``segment``   samples sorted once; each layer is one autograd node doing one matmul per present expert on its
              rows (weight gradients written straight into their expert's slice); the GRU's elementwise maths
              runs once on the whole sorted batch; one host sync per batch
``auto``      the measured choice (docs/performance.md): one sample on CPU -> that expert's weights directly
              (reading the index costs no device sync there); one sample on CUDA -> ``gather``; several
              samples -> ``segment`` when gradients are recorded (training), ``grouped`` otherwise; a
              one-expert bank never dispatches at all
============  =================================================================================================

Every mode computes the same function (the tests pin agreement to 1e-5, gradients included) and touches only
the weights of experts named in ``index``.

Two banks are registered: ``gru`` (independent experts) and ``lora`` (one shared decoder plus rank-r LoRA adapters
per expert; the unadapted shared decoder is the Global Expert when the router has one).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from moedrive.registry import register_expert
from moedrive.types import NUM_WAYPOINTS, TEACHER_FEATURE_DIM, ExpertOutput

# ---------------------------------------------------------------------------------------------------------------
# Stacked layers. Each supports these applications:
#   all(x [B, in])                -> [E, B, out]  every expert on shared inputs
#   all(x [E, B, in])             -> [E, B, out]  every expert on its own inputs
#   select(x [B, in], gathered)   -> [B, out]     each sample through its own expert (weights gathered once)
#   expert_fn(e, views)(x [N, in]) -> [N, out]    expert e on rows that all belong to it (views, no copies)
#   padded(x [P, M, in], stacked) -> [P, M, out]  the experts of ``stack(experts)`` on their own row blocks


class WeightViews:
    """Per-forward cache of each layer's per-expert weight views.

    Under autograd every ``weight[e]`` is its own ``select`` node whose backward allocates a zero tensor of the
    whole stacked weight; one ``unbind`` per layer and forward has a single backward (a ``stack``) instead. Without
    gradients a ``select`` per used expert is cheapest (a batch of one creates one view per layer).
    """

    def __init__(self) -> None:
        self._cache: dict[tuple[int, int], tuple[Tensor, ...]] = {}

    def get(self, param: Tensor, e: int) -> Tensor:
        if param.requires_grad and torch.is_grad_enabled():
            key = (id(param), -1)
            if key not in self._cache:
                self._cache[key] = param.unbind(0)
            return self._cache[key][e]
        key = (id(param), e)
        if key not in self._cache:
            self._cache[key] = (param.select(0, e),)
        return self._cache[key][0]


Segments = tuple[tuple[int, int, int], ...]
"""``(expert, start, stop)`` row ranges of a batch sorted by expert; expert -1 marks rows whose output is zero."""


def _autocast_dtype(device_type: str) -> torch.dtype | None:
    """The autocast dtype active for ``device_type``, or None (``torch.is_autocast_enabled(device)`` is 2.4+)."""
    try:
        if torch.is_autocast_enabled(device_type):
            return torch.get_autocast_dtype(device_type)
    except TypeError:  # pragma: no cover - torch < 2.4
        if device_type == "cpu" and torch.is_autocast_cpu_enabled():
            return torch.get_autocast_cpu_dtype()
        if device_type == "cuda" and torch.is_autocast_enabled():
            return torch.get_autocast_gpu_dtype()
    return None


class _SegmentLinear(torch.autograd.Function):
    """``y[s:t] = x[s:t] @ W[e]^T + b[e]`` for each segment: one matmul per expert, one autograd node per layer.

    Splitting the stacked weight into per-expert views under autograd costs a full-size copy per layer in the
    backward (``unbind``'s backward stacks the pieces); here each expert's weight gradient is written straight
    into its slice of one ``[E, out, in]`` gradient, and the elementwise GRU maths around it runs once on the
    whole sorted batch instead of once per expert. Under autocast the matmuls run in the autocast dtype, as
    ``F.linear`` would (only the used experts' weights are cast), and gradients come back in the inputs' dtypes.
    """

    @staticmethod
    def forward(ctx: Any, x: Tensor, weight: Tensor, bias: Tensor | None, segments: Segments) -> Tensor:
        autocast = _autocast_dtype(x.device.type)
        dtype = autocast or torch.promote_types(x.dtype, weight.dtype)
        ctx.x_dtype, ctx.native = x.dtype, dtype == weight.dtype == x.dtype and autocast is None
        ctx.segments = segments
        ctx.absent = sorted(set(range(weight.shape[0])) - {e for e, _, _ in segments})
        ctx.has_bias = bias is not None
        if ctx.native:  # the common case: no casts, no autocast context
            out = _segment_forward(x, weight, bias, segments)
        else:
            x = x.to(dtype)
            with torch.autocast(x.device.type, enabled=False):
                out = _segment_forward(x, weight, bias, segments, dtype)
        ctx.save_for_backward(x, weight)
        return out

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, ...]:
        if ctx.native:
            return _segment_backward(ctx, grad.contiguous(), None)
        with torch.autocast(grad.device.type, enabled=False):
            return _segment_backward(ctx, grad, ctx.saved_tensors[0].dtype)


def _segment_forward(
    x: Tensor, weight: Tensor, bias: Tensor | None, segments: Segments, dtype: torch.dtype | None = None
) -> Tensor:
    out = x.new_empty(x.shape[0], weight.shape[1])
    for e, start, stop in segments:
        rows = out[start:stop]
        if e < 0:
            rows.zero_()
            continue
        w = weight[e] if dtype is None else weight[e].to(dtype)
        if bias is not None:
            torch.addmm(bias[e] if dtype is None else bias[e].to(dtype), x[start:stop], w.t(), out=rows)
        else:
            torch.mm(x[start:stop], w.t(), out=rows)
    return out


def _segment_backward(ctx: Any, grad: Tensor, dtype: torch.dtype | None) -> tuple[Tensor | None, ...]:
    """Gradients of :class:`_SegmentLinear`; ``dtype`` is the (autocast) compute dtype, None when native."""
    x, weight = ctx.saved_tensors
    if dtype is not None:
        grad = grad.to(dtype).contiguous()
    grad_x = grad_w = grad_b = None
    if ctx.needs_input_grad[0]:
        grad_x = torch.empty_like(x)
        for e, start, stop in ctx.segments:
            if e < 0:
                grad_x[start:stop].zero_()
            else:
                w = weight[e] if dtype is None else weight[e].to(dtype)
                torch.mm(grad[start:stop], w, out=grad_x[start:stop])
        if grad_x.dtype != ctx.x_dtype:
            grad_x = grad_x.to(ctx.x_dtype)
    if ctx.needs_input_grad[1]:
        grad_w = torch.empty_like(weight)
        for e, start, stop in ctx.segments:
            if e < 0:
                continue
            if dtype is None:
                torch.mm(grad[start:stop].t(), x[start:stop], out=grad_w[e])
            else:
                grad_w[e].copy_(grad[start:stop].t() @ x[start:stop])
        for e in ctx.absent:  # experts without rows get zero, as with any routed expert
            grad_w[e].zero_()
    if ctx.has_bias and ctx.needs_input_grad[2]:
        grad_b = weight.new_empty(weight.shape[0], weight.shape[1])
        for e, start, stop in ctx.segments:
            if e < 0:
                continue
            if dtype is None:
                torch.sum(grad[start:stop], dim=0, out=grad_b[e])
            else:
                grad_b[e].copy_(grad[start:stop].sum(dim=0))
        for e in ctx.absent:
            grad_b[e].zero_()
    return grad_x, grad_w, grad_b, None


def segment_linear(x: Tensor, weight: Tensor, bias: Tensor | None, segments: Segments) -> Tensor:
    """Rows ``start:stop`` of ``x`` through expert ``e``'s linear layer for each ``(e, start, stop)``."""
    return _SegmentLinear.apply(x.contiguous(), weight, bias, segments)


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

    def dense_weights(self, e: int, views: WeightViews) -> tuple[Tensor, Tensor]:
        """Expert ``e`` as a plain (weight [out, in], bias [out]) pair of views."""
        return views.get(self.weight, e), views.get(self.bias, e)

    def expert_fn(self, e: int, views: WeightViews) -> Callable[[Tensor], Tensor]:
        weight, bias = self.dense_weights(e, views)
        return lambda x: F.linear(x, weight, bias)

    def stack(self, experts: list[int], views: WeightViews) -> tuple[Tensor, Tensor]:
        """The listed experts' weights ``[P, in, out]`` / ``[P, 1, out]`` (no copy when all are listed)."""
        if experts == list(range(self.weight.shape[0])):
            weight, bias = self.weight, self.bias
        else:  # stack views: only the listed experts' weights are read
            weight = torch.stack([views.get(self.weight, e) for e in experts])
            bias = torch.stack([views.get(self.bias, e) for e in experts])
        return weight.transpose(1, 2), bias[:, None, :]

    def padded(self, x: Tensor, stacked: tuple[Tensor, Tensor]) -> Tensor:
        weight_t, bias = stacked
        return torch.baddbmm(bias, x, weight_t)

    def segment(self, x: Tensor, segments: Segments) -> Tensor:
        return segment_linear(x, self.weight, self.bias, segments)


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
        # Host copies of the slot table: per-expert code reads these, never the buffers (no device syncs).
        self.slots: list[int] = [int(s) for s in slot_of_expert.tolist()]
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
        """The indexed experts' adapters only (an unadapted expert reads slot 0 and scales it by zero)."""
        slots = self.slot_of_expert[index]
        mask = (self.adapted[index] * self.scale)[:, None, None]
        return self.lora_a[slots], self.lora_b[slots] * mask

    def select(self, x: Tensor, gathered: tuple[Tensor, Tensor]) -> Tensor:
        a, b = gathered  # [B, r, in], [B, out, r]
        low_rank = torch.bmm(a, x[:, :, None])
        return F.linear(x, self.weight, self.bias) + torch.bmm(b, low_rank)[:, :, 0]

    def expert(self, x: Tensor, e: int) -> Tensor:
        base = F.linear(x, self.weight, self.bias)
        slot = self.slots[e]
        if slot < 0:
            return base
        return base + self.scale * F.linear(F.linear(x, self.lora_a[slot]), self.lora_b[slot])

    def dense_weights(self, e: int, views: WeightViews) -> tuple[Tensor, Tensor] | None:
        """The unadapted expert's (weight, bias); ``None`` for an adapted one (it stays in low-rank form)."""
        return (self.weight, self.bias) if self.slots[e] < 0 else None

    def expert_fn(self, e: int, views: WeightViews) -> Callable[[Tensor], Tensor]:
        slot = self.slots[e]
        if slot < 0:
            return lambda x: F.linear(x, self.weight, self.bias)
        a, b = views.get(self.lora_a, slot), views.get(self.lora_b, slot)
        return lambda x: F.linear(x, self.weight, self.bias) + self.scale * F.linear(F.linear(x, a), b)

    def stack(self, experts: list[int], views: WeightViews) -> tuple[Tensor, Tensor]:
        """The listed experts' adapters ``[P, in, r]`` / ``[P, r, out]`` (zero for the unadapted expert)."""
        a_rows, b_rows = [], []
        for e in experts:
            slot = self.slots[e]
            if slot < 0:
                a_rows.append(self.lora_a.new_zeros(self.lora_a.shape[1:]))
                b_rows.append(self.lora_b.new_zeros(self.lora_b.shape[1:]))
            else:
                a_rows.append(views.get(self.lora_a, slot))
                b_rows.append(views.get(self.lora_b, slot) * self.scale)
        return torch.stack(a_rows).transpose(1, 2), torch.stack(b_rows).transpose(1, 2)

    def padded(self, x: Tensor, stacked: tuple[Tensor, Tensor]) -> Tensor:
        a_t, b_t = stacked
        return F.linear(x, self.weight, self.bias) + torch.bmm(torch.bmm(x, a_t), b_t)

    def segment(self, x: Tensor, segments: Segments) -> Tensor:
        """Shared layer on every row plus each segment's adapter (none on the unadapted expert's rows)."""
        adapter_segments = tuple((self.slots[e], start, stop) for e, start, stop in segments)
        low_rank = segment_linear(x, self.lora_a, None, adapter_segments)
        return F.linear(x, self.weight, self.bias) + self.scale * segment_linear(
            low_rank, self.lora_b, None, adapter_segments
        )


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
    """How routed samples reach their experts: ``gather`` (per-sample weights, no host sync), ``grouped``
    (samples sorted by expert, each present expert once on its rows), ``padded`` (sorted into a padded
    [experts, rows] layout, one bmm per layer), ``auto`` (the measured choice; see the module docstring)."""


DISPATCH_MODES = ("auto", "gather", "grouped", "padded", "segment")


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

    def forward(
        self, feature: Tensor, target_point: Tensor, index: Tensor | int | None = None
    ) -> ExpertOutput:
        """Decode with expert ``index[b]`` for sample ``b``, with expert ``index`` for every sample when it is an
        ``int``, or with every expert when ``index`` is None."""
        if index is None:
            target = target_point.expand(self.num_experts, *target_point.shape)
            return self._decode(feature, target, lambda layer, x: layer.all(x))
        if isinstance(index, int):
            if not 0 <= index < self.num_experts:
                raise IndexError(f"expert {index} out of range for a bank of {self.num_experts}")
            return self._decode_expert(feature, target_point, index, WeightViews())
        if index.dtype != torch.long:
            index = index.to(torch.long)
        dispatch = self.resolve_dispatch(index)
        if dispatch == "single":
            return self._decode_expert(feature, target_point, int(index.item()), WeightViews())
        if dispatch == "constant":
            return self._decode_expert(feature, target_point, 0, WeightViews())
        if dispatch == "grouped":
            return self._grouped(feature, target_point, index)
        if dispatch == "padded":
            return self._padded(feature, target_point, index)
        if dispatch == "segment":
            return self._segment(feature, target_point, index)
        return self._gather(feature, target_point, index)

    def resolve_dispatch(self, index: Tensor) -> str:
        """The scheme a routed call uses: the configured mode, or for ``auto`` the measured choice.

        ``constant`` (a one-expert bank: no routing at all) and ``single`` (one sample on CPU, where reading the
        index costs no device sync) run the expert's weights directly, like a plain decoder.
        """
        if self.num_experts == 1:
            return "constant"
        dispatch = self.config.dispatch
        if dispatch != "auto":
            return dispatch
        if index.shape[0] == 1:
            return "gather" if index.device.type != "cpu" else "single"
        if torch.is_grad_enabled() and self.gru_hh.weight.requires_grad:
            return "segment"  # forward + backward: faster than grouped (docs/performance.md)
        return "grouped"

    # -- dispatch schemes -------------------------------------------------------------------------------------
    def _gather(self, feature: Tensor, target_point: Tensor, index: Tensor) -> ExpertOutput:
        cache: dict[int, tuple[Tensor, Tensor]] = {}

        def apply(layer: BankLayer, x: Tensor) -> Tensor:
            key = id(layer)
            if key not in cache:  # gather each layer's weights once per forward, not once per GRU step
                cache[key] = layer.gather(index)
            return layer.select(x, cache[key])

        return self._decode(feature, target_point, apply)

    def _grouped(self, feature: Tensor, target_point: Tensor, index: Tensor) -> ExpertOutput:
        """Sort samples by expert and run each present expert once on its contiguous rows (one host sync)."""
        counts = torch.bincount(index, minlength=self.num_experts).tolist()
        present = [e for e, count in enumerate(counts) if count]
        views = WeightViews()
        if len(present) == 1:  # every sample on one expert: no reordering at all
            return self._decode_expert(feature, target_point, present[0], views)
        order = torch.argsort(index, stable=True)
        feature, target_point = feature[order], target_point[order]
        parts: list[ExpertOutput] = []
        start = 0
        for expert in present:
            rows = slice(start, start + counts[expert])
            start += counts[expert]
            parts.append(self._decode_expert(feature[rows], target_point[rows], expert, views))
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

    def _segment(self, feature: Tensor, target_point: Tensor, index: Tensor) -> ExpertOutput:
        """Sort samples by expert once; each layer is one segmented matmul, the GRU maths runs on the whole
        sorted batch (one host sync: the segment bounds)."""
        counts = torch.bincount(index, minlength=self.num_experts).tolist()
        present = [e for e, count in enumerate(counts) if count]
        if len(present) == 1:
            return self._decode_expert(feature, target_point, present[0], WeightViews())
        segments, start = [], 0
        for e in present:
            segments.append((e, start, start + counts[e]))
            start += counts[e]
        frozen = tuple(segments)
        order = torch.argsort(index, stable=True)
        out = self._decode(feature[order], target_point[order], lambda layer, x: layer.segment(x, frozen))
        inverse = torch.empty_like(order)
        inverse[order] = torch.arange(order.numel(), device=order.device)

        def unsort(x: Tensor | None) -> Tensor | None:
            return None if x is None else x[inverse]

        return ExpertOutput(
            waypoints=unsort(out.waypoints), value=unsort(out.value), feature=unsort(out.feature)
        )  # type: ignore[arg-type]

    def _padded(self, feature: Tensor, target_point: Tensor, index: Tensor) -> ExpertOutput:
        """Sort samples into ``[present experts, largest group]`` blocks and decode all blocks with one bmm per
        layer (one host sync; padding rows are zero inputs whose outputs are dropped)."""
        counts_t = torch.bincount(index, minlength=self.num_experts)
        counts = counts_t.tolist()
        present = [e for e, count in enumerate(counts) if count]
        views = WeightViews()
        if len(present) == 1:
            return self._decode_expert(feature, target_point, present[0], views)
        width, batch = max(counts), index.shape[0]
        device = index.device
        block_of = torch.full((self.num_experts,), -1, dtype=torch.long)
        block_of[present] = torch.arange(len(present))
        block_of = block_of.to(device)
        order = torch.argsort(index, stable=True)
        sorted_index = index[order]
        starts = torch.cumsum(counts_t, 0) - counts_t
        position = torch.arange(batch, device=device) - starts[sorted_index]
        row_of_sorted = block_of[sorted_index] * width + position  # padded row of each sorted sample
        row_of_sample = torch.empty_like(row_of_sorted)
        row_of_sample[order] = row_of_sorted
        # source sample of each padded row; padding rows read an appended zero row
        source = torch.full((len(present) * width,), batch, dtype=torch.long, device=device)
        source[row_of_sample] = torch.arange(batch, device=device)

        def pad(x: Tensor) -> Tensor:
            x = torch.cat([x, x.new_zeros(1, *x.shape[1:])])[source]
            return x.view(len(present), width, *x.shape[1:])

        stacked: dict[int, tuple[Tensor, Tensor]] = {}

        def apply(layer: BankLayer, x: Tensor) -> Tensor:
            key = id(layer)
            if key not in stacked:
                stacked[key] = layer.stack(present, views)
            return layer.padded(x, stacked[key])

        out = self._decode(pad(feature), pad(target_point), apply)

        def unpad(x: Tensor | None) -> Tensor | None:
            return None if x is None else x.reshape(-1, *x.shape[2:])[row_of_sample]

        return ExpertOutput(
            waypoints=unpad(out.waypoints), value=unpad(out.value), feature=unpad(out.feature)
        )  # type: ignore[arg-type]

    # -- decoders ---------------------------------------------------------------------------------------------
    def _decode_expert(self, feature: Tensor, target: Tensor, e: int, views: WeightViews) -> ExpertOutput:
        """Expert ``e`` on rows that all belong to it: its weights used directly (``F.linear`` on views).

        When the expert has plain GRU weights the recurrence is ``torch.gru_cell`` (one op per step, exactly
        ``nn.GRUCell``); a LoRA-adapted expert keeps its low-rank form.
        """
        ih, hh = self.gru_ih.dense_weights(e, views), self.gru_hh.dense_weights(e, views)
        if ih is None or hh is None:
            return self._decode(feature, target, lambda layer, x: layer.expert_fn(e, views)(x))
        cfg = self.config
        output = self.output.expert_fn(e, views)
        h = feature
        x = feature.new_zeros(feature.shape[0], 2)
        waypoints = []
        for _ in range(cfg.num_waypoints):
            h = torch.gru_cell(torch.cat([x, target], dim=-1), h, ih[0], hh[0], ih[1], hh[1])
            x = x + output(h)
            waypoints.append(x)
        out = ExpertOutput(waypoints=torch.stack(waypoints, dim=-2))
        self._heads(out, feature, lambda layer, x: layer.expert_fn(e, views)(x))
        return out

    def _heads(
        self, out: ExpertOutput, feature: Tensor, apply: Callable[[BankLayer, Tensor], Tensor]
    ) -> None:
        cfg = self.config
        if cfg.value_head:
            v = F.relu(apply(self.value_1, feature))
            v = F.relu(F.dropout(apply(self.value_2, v), cfg.dropout, self.training))
            out.value = apply(self.value_3, v)
        if cfg.feature_head:
            out.feature = F.relu(apply(self.feature_out, feature))

    def _decode(
        self, feature: Tensor, target: Tensor, apply: Callable[[BankLayer, Tensor], Tensor]
    ) -> ExpertOutput:
        """The GRU recurrence written out, for layers applied through ``apply`` (all / gathered / padded)."""
        cfg = self.config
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

"""The layers an expert bank is built from: every expert's copy of one ``Linear``, in one of two forms.

- :class:`StackedLinear`: ``E`` independent layers, weights stacked ``[E, out, in]`` (the ``gru`` bank);
- :class:`LoRALinear`: one shared layer plus a rank-``r`` adapter per adapted expert (the ``lora`` bank).

Each supports the applications the dispatch schemes (:mod:`moedrive.models.experts.dispatch`) need:

    all(x [B, in])                 -> [E, B, out]  every expert on shared inputs
    all(x [E, B, in])              -> [E, B, out]  every expert on its own inputs
    select(x [B, in], gathered)    -> [B, out]     each sample through its own expert (weights gathered once)
    expert_fn(e, views)(x [N, in]) -> [N, out]     expert e on rows that all belong to it (views, no copies)
    segment(x [N, in], segments)   -> [N, out]     sorted rows, each segment through its expert (one autograd node)
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn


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

    def segment(self, x: Tensor, segments: Segments) -> Tensor:
        """Shared layer on every row plus each segment's adapter (none on the unadapted expert's rows)."""
        adapter_segments = tuple((self.slots[e], start, stop) for e, start, stop in segments)
        low_rank = segment_linear(x, self.lora_a, None, adapter_segments)
        return F.linear(x, self.weight, self.bias) + self.scale * segment_linear(
            low_rank, self.lora_b, None, adapter_segments
        )


BankLayer = StackedLinear | LoRALinear
"""A layer of an expert bank (either form)."""

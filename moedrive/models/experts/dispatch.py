"""How routed samples reach their experts: the dispatch schemes of an expert bank.

An :class:`ExpertBank` (the base of every expert bank, the ``experts`` registry's contract) holds every expert of
a policy with their weights stacked along a leading expert dimension (see :mod:`moedrive.models.experts.layers`):

- ``bank(feature, target_point, index)`` runs, for each sample ``b``, only expert ``index[b]``: unchosen experts
  do no work (a batch of one costs one expert, whatever the number of experts);
- ``bank(feature, target_point, e)`` with a Python ``int`` runs expert ``e`` on every sample (GEMINUS' dense
  Global Expert in training): plain ``F.linear`` on that expert's weights, no gather, no sort;
- ``bank(feature, target_point, None)`` runs every expert on every sample (analysis, the tau sweep, Fig. 6).

Dispatch (``experts.dispatch``):

============  =================================================================================================
``gather``    per-sample gathered weights + ``bmm``; no host synchronisation (the CUDA batch-of-one path)
``grouped``   samples sorted by expert, each present expert runs once on its contiguous rows with its own
              weights (``F.linear`` / ``torch.gru_cell`` on views); one host sync per batch (the group sizes)
``segment``   samples sorted once; each layer is one autograd node doing one matmul per present expert on its
              rows (weight gradients written straight into their expert's slice); the elementwise maths runs
              once on the whole sorted batch; one host sync per batch
``auto``      the measured choice (docs/performance.md): one sample on CPU -> that expert's weights directly
              (reading the index costs no device sync there); one sample on CUDA -> ``gather``; several
              samples -> ``segment`` when gradients are recorded (training), ``grouped`` otherwise; a
              one-expert bank never dispatches at all
============  =================================================================================================

Every mode computes the same function (the tests pin agreement to 1e-5, gradients included) and reads only the
weights of experts named in ``index``, whichever layers the expert has (the join MLP of the paper layout
included). A subclass says what one expert computes, through two methods: :meth:`ExpertBank.decode` (the expert
written once for layers applied through a callback, which each scheme supplies) and
:meth:`ExpertBank.decode_expert` (one expert's own weights on rows that all belong to it).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor, nn

from moedrive.models.experts.layers import BankLayer, WeightViews
from moedrive.types import ExpertOutput

DISPATCH_MODES = ("auto", "gather", "grouped", "segment")

Apply = Callable[[BankLayer, Tensor], Tensor]
"""``apply(layer, x)``: one bank layer on ``x``, the way the current dispatch scheme applies layers."""


def check_dispatch(dispatch: str) -> None:
    if dispatch not in DISPATCH_MODES:
        raise ValueError(f"model.experts.dispatch={dispatch!r}: use one of {DISPATCH_MODES}")


class ExpertBank(nn.Module):
    """Base of expert banks: the experts of one policy, one per name, dispatched as the module docstring says.

    Subclasses build their layers and implement :meth:`decode` and :meth:`decode_expert`; ``config.dispatch``
    names the scheme.
    """

    config: Any

    def __init__(self, names: list[str]) -> None:
        super().__init__()
        self.names = list(names)

    @property
    def num_experts(self) -> int:
        return len(self.names)

    # -- what an expert computes (subclasses) -----------------------------------------------------------------
    def decode(self, feature: Tensor, target: Tensor, apply: Apply) -> ExpertOutput:
        """Every layer applied through ``apply`` (all experts / gathered per sample / segmented)."""
        raise NotImplementedError

    def decode_expert(self, feature: Tensor, target: Tensor, e: int, views: WeightViews) -> ExpertOutput:
        """Expert ``e`` on rows that all belong to it, with its own weights (views, no copies)."""
        return self.decode(feature, target, lambda layer, x: layer.expert_fn(e, views)(x))

    def parameter_counts(self) -> tuple[dict[str, int], int]:
        """(parameters of each expert by name, parameters shared by all of them); they sum to the bank's."""
        raise NotImplementedError

    # -- dispatch ---------------------------------------------------------------------------------------------
    def forward(
        self, feature: Tensor, target_point: Tensor, index: Tensor | int | None = None
    ) -> ExpertOutput:
        """Decode with expert ``index[b]`` for sample ``b``, with expert ``index`` for every sample when it is an
        ``int``, or with every expert when ``index`` is None."""
        if index is None:
            target = target_point.expand(self.num_experts, *target_point.shape)
            return self.decode(feature, target, lambda layer, x: layer.all(x))
        if isinstance(index, int):
            if not 0 <= index < self.num_experts:
                raise IndexError(f"expert {index} out of range for a bank of {self.num_experts}")
            return self.decode_expert(feature, target_point, index, WeightViews())
        if index.dtype != torch.long:
            index = index.to(torch.long)
        dispatch = self.resolve_dispatch(index)
        if dispatch == "single":
            return self.decode_expert(feature, target_point, int(index.item()), WeightViews())
        if dispatch == "constant":
            return self.decode_expert(feature, target_point, 0, WeightViews())
        if dispatch == "grouped":
            return self._grouped(feature, target_point, index)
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
        if torch.is_grad_enabled() and any(p.requires_grad for p in self.parameters()):
            return "segment"  # forward + backward: faster than grouped (docs/performance.md)
        return "grouped"

    def _gather(self, feature: Tensor, target_point: Tensor, index: Tensor) -> ExpertOutput:
        cache: dict[int, tuple[Tensor, Tensor]] = {}

        def apply(layer: BankLayer, x: Tensor) -> Tensor:
            key = id(layer)
            if key not in cache:  # gather each layer's weights once per forward, not once per GRU step
                cache[key] = layer.gather(index)
            return layer.select(x, cache[key])

        return self.decode(feature, target_point, apply)

    def _counts(self, index: Tensor) -> tuple[list[int], list[int]]:
        """(rows per expert, present experts): the one host sync of the sorting schemes."""
        counts = torch.bincount(index, minlength=self.num_experts).tolist()
        return counts, [e for e, count in enumerate(counts) if count]

    @staticmethod
    def _order(index: Tensor) -> tuple[Tensor, Tensor]:
        """(stable order sorting samples by expert, its inverse)."""
        order = torch.argsort(index, stable=True)
        inverse = torch.empty_like(order)
        inverse[order] = torch.arange(order.numel(), device=order.device)
        return order, inverse

    def _grouped(self, feature: Tensor, target_point: Tensor, index: Tensor) -> ExpertOutput:
        """Sort samples by expert and run each present expert once on its contiguous rows (one host sync)."""
        counts, present = self._counts(index)
        views = WeightViews()
        if len(present) == 1:  # every sample on one expert: no reordering at all
            return self.decode_expert(feature, target_point, present[0], views)
        order, inverse = self._order(index)
        feature, target_point = feature[order], target_point[order]
        parts: list[ExpertOutput] = []
        start = 0
        for expert in present:
            rows = slice(start, start + counts[expert])
            start += counts[expert]
            parts.append(self.decode_expert(feature[rows], target_point[rows], expert, views))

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
        """Sort samples by expert once; each layer is one segmented matmul, the elementwise maths runs on the
        whole sorted batch (one host sync: the segment bounds)."""
        counts, present = self._counts(index)
        if len(present) == 1:
            return self.decode_expert(feature, target_point, present[0], WeightViews())
        order, inverse = self._order(index)
        segments, start = [], 0
        for e in present:
            segments.append((e, start, start + counts[e]))
            start += counts[e]
        frozen = tuple(segments)
        out = self.decode(feature[order], target_point[order], lambda layer, x: layer.segment(x, frozen))

        def unsort(x: Tensor | None) -> Tensor | None:
            return None if x is None else x[inverse]

        return ExpertOutput(
            waypoints=unsort(out.waypoints), value=unsort(out.value), feature=unsort(out.feature)
        )  # type: ignore[arg-type]

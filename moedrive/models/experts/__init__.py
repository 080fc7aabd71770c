"""Expert banks: the trajectory planners a router dispatches to (``experts`` registry: ``gru``, ``lora``).

By role:

- :mod:`~moedrive.models.experts.layers`: the stacked / LoRA linear layers banks are built from;
- :mod:`~moedrive.models.experts.dispatch`: :class:`ExpertBank`, the base of every bank (any expert maths), and
  how routed samples reach their experts;
- :mod:`~moedrive.models.experts.gru`: TCP's trajectory planner (join MLP + GRU + heads): :class:`PlannerBank`
  (an :class:`ExpertBank` of TCP planners, built from :meth:`~PlannerBank.make_layer`) and the ``gru`` bank;
- :mod:`~moedrive.models.experts.lora`: one shared planner with LoRA adapters, the ``lora`` bank.

The public names are offered here: ``from moedrive.models.experts import ExpertBank, PlannerBank``.
"""

from moedrive.models.experts.dispatch import DISPATCH_MODES, ExpertBank
from moedrive.models.experts.gru import GRUExpertBank, GRUExpertConfig, PlannerBank
from moedrive.models.experts.layers import (
    BankLayer,
    LoRALinear,
    Segments,
    StackedLinear,
    WeightViews,
    segment_linear,
)
from moedrive.models.experts.lora import LoRAExpertBank, LoRAExpertConfig

__all__ = [
    "DISPATCH_MODES",
    "BankLayer",
    "PlannerBank",
    "GRUExpertBank",
    "GRUExpertConfig",
    "LoRAExpertBank",
    "LoRAExpertConfig",
    "LoRALinear",
    "ExpertBank",
    "Segments",
    "StackedLinear",
    "WeightViews",
    "segment_linear",
]

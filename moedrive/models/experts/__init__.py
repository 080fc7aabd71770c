"""Expert banks: the trajectory planners a router dispatches to (``experts`` registry: ``gru``, ``lora``).

By role:

- :mod:`~moedrive.models.experts.layers`: the stacked / LoRA linear layers banks are built from;
- :mod:`~moedrive.models.experts.dispatch`: :class:`RoutedBank`, how routed samples reach their experts;
- :mod:`~moedrive.models.experts.gru`: TCP's trajectory planner (join MLP + GRU + heads): :class:`ExpertBank`
  (the base of planner banks, built from :meth:`~ExpertBank.make_layer`) and the ``gru`` bank;
- :mod:`~moedrive.models.experts.lora`: one shared planner with LoRA adapters, the ``lora`` bank.

The public names are re-exported here, so ``from moedrive.models.experts import ExpertBank`` keeps working.
"""

from moedrive.models.experts.dispatch import DISPATCH_MODES, RoutedBank
from moedrive.models.experts.gru import ExpertBank, GRUExpertBank, GRUExpertConfig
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
    "ExpertBank",
    "GRUExpertBank",
    "GRUExpertConfig",
    "LoRAExpertBank",
    "LoRAExpertConfig",
    "LoRALinear",
    "RoutedBank",
    "Segments",
    "StackedLinear",
    "WeightViews",
    "segment_linear",
]

"""The uncertainty-threshold (tau) sweep of Section IV.D, open loop and without retraining or re-evaluating.

GEMINUS' Dual-aware Router decides with ``U(x) >= tau -> Global Expert, else argmax scene expert``. Only that last
comparison depends on tau: the encoders, the router's probabilities and the experts' trajectories do not. So one
pass over the data that keeps, per sample, the router probabilities and the experts' trajectories is enough to
produce, for any tau, the figures a separate evaluation with that tau produces:

1. :func:`collect_routing_pass` runs the encoders once, the router once and the expert bank once per batch, and
   stores the results with the labels in a :class:`RoutingRecord`;
2. :func:`metrics_for_tau` re-routes from the stored probabilities with the router's own ``assign_for_tau``,
   picks the routed trajectory out of the stored ones and measures it with the very metrics the Lightning module
   uses (:class:`~moedrive.training.metrics.WaypointL2`, :class:`~moedrive.training.metrics.RoutingStats`,
   :func:`~moedrive.training.metrics.metrics_dict`);
3. :func:`sweep` does that for each threshold (0.0, 0.1, ..., 1.0 by default): a millisecond or two each.

Which trajectories are kept (``experts=``): whatever tau is, a threshold router sends a sample either to its
fallback expert (tau -> -inf: the Global Expert) or to its confident choice (tau -> +inf: the argmax scene
expert). ``"candidates"`` (default) decodes just those two per sample, in one bank call: a third of the decoding
of all six GEMINUS experts, which matters where the encoders are small. ``"all"`` decodes every expert
(``index=None``; for analyses beyond the sweep). Either way nothing is decoded twice.

The pass and the re-routing are :mod:`.routing`; the table, the plots (:func:`plot_metrics_vs_tau`,
:func:`plot_utilization_vs_tau`) and the files :mod:`.report`. The ``moedrive tau-sweep`` command
(:mod:`moedrive.cli.tau_sweep`) wires this to a checkpoint and the test split; see ``docs/tau_sweep.md``.
"""

from __future__ import annotations

from moedrive.evaluation.tau_sweep.report import (
    markdown_table,
    plot_metrics_vs_tau,
    plot_utilization_vs_tau,
    write_sweep,
)
from moedrive.evaluation.tau_sweep.routing import (
    DEFAULT_TAUS,
    EXPERT_SETS,
    RoutingRecord,
    TauSweepError,
    check_threshold_router,
    collect_routing_pass,
    metrics_for_tau,
    sweep,
    tau_key,
)

__all__ = [
    "DEFAULT_TAUS",
    "EXPERT_SETS",
    "RoutingRecord",
    "TauSweepError",
    "check_threshold_router",
    "collect_routing_pass",
    "markdown_table",
    "metrics_for_tau",
    "plot_metrics_vs_tau",
    "plot_utilization_vs_tau",
    "sweep",
    "tau_key",
    "write_sweep",
]

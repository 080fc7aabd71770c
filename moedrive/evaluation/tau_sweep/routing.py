"""The tau sweep's single pass and its re-routing: :func:`collect_routing_pass`, :func:`metrics_for_tau`,
:func:`sweep` (the package doc, :mod:`moedrive.evaluation.tau_sweep`, says why one pass is enough)."""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from moedrive.models.routers import ThresholdRouter, normalized_entropy
from moedrive.training.metrics import RoutingStats, WaypointL2, metrics_dict
from moedrive.types import SCENARIO, SCENARIO_MULTI, TARGET_POINT, WAYPOINTS, Batch, to_device

DEFAULT_TAUS: tuple[float, ...] = tuple(round(0.1 * i, 1) for i in range(11))
"""The paper's grid: 0.0 to 1.0 in steps of 0.1."""

EXPERT_SETS = ("candidates", "all")


class TauSweepError(ValueError):
    """The model or data cannot be swept over tau (e.g. a router without an uncertainty threshold)."""


@dataclass
class RoutingRecord:
    """Everything a tau-dependent open-loop evaluation needs, per sample, from one pass over the data.

    ``N`` samples, ``S`` scene experts / subsets, ``K`` waypoints, ``C`` trajectories kept per sample (2 for
    ``experts="candidates"``, every expert for ``"all"``). Expert indices follow the router's ``expert_names``
    (for GEMINUS ``[global, *scenes]``).
    """

    probs: Tensor
    """[N, S] router probabilities over the scene experts (the model's dtype: decisions are re-made on them)."""
    waypoints: Tensor
    """[C, N, K, 2] kept trajectories: slot ``c`` of sample ``n`` is expert ``experts[c, n]``'s."""
    experts: Tensor
    """i64 [C, N] which expert each kept trajectory belongs to (``arange(E)`` per sample for ``"all"``)."""
    target: Tensor
    """[N, K, 2] ground-truth waypoints."""
    scenario: Tensor
    """i64 [N] single-label subset id."""
    scenario_multi: Tensor
    """bool [N, S] every subset the sample belongs to."""
    predicted: Tensor | None
    """i64 [N] the router's predicted subset (``router.predicted_scenario``; tau-independent), or None."""
    expert_names: list[str]
    router_name: str
    """Class name of the router that produced the record (for messages)."""
    tau: float
    """The model's configured threshold (what an ordinary evaluation would use)."""
    assign_for_tau: Callable[[Tensor, float], Tensor]
    """The router's ``assign_for_tau``: (probs, tau) -> expert index per sample."""

    @property
    def num_samples(self) -> int:
        return int(self.target.shape[0])

    @property
    def uncertainty(self) -> Tensor:
        """U(x) = H(p) / log N per sample."""
        return normalized_entropy(self.probs)

    def assignment(self, tau: float) -> Tensor:
        """Expert index per sample for threshold ``tau`` (exactly the router's inference decision)."""
        return self.assign_for_tau(self.probs, float(tau))

    def select(self, assignment: Tensor) -> Tensor:
        """[N, K, 2] each sample's trajectory from expert ``assignment[n]`` (which must have been kept)."""
        hit = self.experts == assignment.to(self.experts.device)[None]  # [C, N]
        if not bool(hit.any(0).all()):
            missing = int((~hit.any(0)).sum())
            raise TauSweepError(
                f"{missing} sample(s) are routed to an expert whose trajectory was not kept; the router "
                f"{self.router_name} routes beyond its fallback and confident choices: collect with experts='all'"
            )
        slot = hit.to(torch.int32).argmax(0)
        return self.waypoints[slot, torch.arange(self.num_samples, device=slot.device)]


def check_threshold_router(router: nn.Module) -> None:
    """Raise :class:`TauSweepError` unless ``router`` decides with an uncertainty threshold ``tau``.

    A threshold router implements :class:`~moedrive.models.routers.ThresholdRouter`: a ``tau`` attribute and an
    ``assign_for_tau(probs, tau)`` method giving its inference assignment (``DualAwareRouter`` and its subclasses).
    """
    name = type(router).__name__
    if not isinstance(router, ThresholdRouter):
        raise TauSweepError(
            f"router {name} has no uncertainty threshold (no 'tau' attribute and 'assign_for_tau' method): "
            "the tau sweep applies only to threshold routers such as 'dual_aware' (GEMINUS, "
            "DualAwareRouter and its subclasses). Evaluate this model with 'moedrive test' instead."
        )


@contextlib.contextmanager
def _waypoints_only(bank: nn.Module) -> Iterator[None]:
    """Skip the expert bank's value and feature heads for the duration (the sweep needs only trajectories).

    Those heads are distillation targets for training; decoding several experts per sample they would cost
    about half as much again as the GRU. The bank reads ``config.value_head``/``config.feature_head`` on each
    call, so swapping in a copy of its config (restored afterwards) is enough; trajectories are computed by the
    same code as with the heads.
    """
    config = getattr(bank, "config", None)
    fields = {f.name for f in dataclasses.fields(config)} if dataclasses.is_dataclass(config) else set()
    if not {"value_head", "feature_head"} <= fields:
        yield
        return
    bank.config = dataclasses.replace(config, value_head=False, feature_head=False)
    try:
        yield
    finally:
        bank.config = config


def collect_routing_pass(
    module: nn.Module,
    dataloader: Iterable[Batch],
    device: torch.device | str = "cpu",
    progress: bool = False,
    max_batches: int | None = None,
    experts: str = "candidates",
) -> RoutingRecord:
    """One pass over ``dataloader`` in eval mode, keeping what :func:`metrics_for_tau` needs for any tau.

    Per batch: the encoders run once, the router once (eval mode: its probabilities) and the expert bank once,
    on each sample's fallback and confident experts (``experts="candidates"``) or on every expert (``"all"``,
    ``index=None``). The routed expert is *not* decoded separately: for any tau its trajectory is picked from
    the kept ones. The router's eval-mode assignment is checked against ``assign_for_tau(probs, router.tau)``
    on every batch, so a router whose decision depends on anything else is refused rather than swept wrongly.

    Args:
        module: a :class:`~moedrive.training.module.MoEDriveModule` (or a bare ``DrivingPolicy``).
        dataloader: batches following :mod:`moedrive.types` (``scenario`` and ``scenario_multi`` included).
        device: where to run; the module is moved there (and its train/eval mode restored afterwards).
        progress: show a tqdm progress bar.
        max_batches: stop after this many batches (as Lightning's ``limit_test_batches``).
        experts: ``"candidates"`` or ``"all"`` (see the module docstring).
    """
    if experts not in EXPERT_SETS:
        raise TauSweepError(f"experts={experts!r}; use one of {EXPERT_SETS}")
    policy = getattr(module, "policy", module)
    for part in ("encode", "router", "experts"):
        if not hasattr(policy, part):
            raise TauSweepError(f"{type(module).__name__} is not a moedrive policy/module (no {part!r})")
    router = policy.router
    check_threshold_router(router)
    tau = float(router.tau)
    assign = router.assign_for_tau
    num_experts = len(router.expert_names)

    was_training = module.training
    module.to(device)
    module.eval()
    parts: dict[str, list[Tensor]] = {
        k: [] for k in ("probs", "waypoints", "experts", "target", "scenario", "multi", "predicted")
    }
    has_predicted = True
    batches: Iterable[Batch] = dataloader
    if progress:
        from tqdm.auto import tqdm

        total = len(dataloader) if hasattr(dataloader, "__len__") else None  # type: ignore[arg-type]
        if total is not None and max_batches is not None:
            total = min(total, max_batches)
        batches = tqdm(dataloader, total=total, desc="tau-sweep: evaluation pass", unit="batch")
    try:
        with torch.inference_mode(), _waypoints_only(policy.experts):
            for i, batch in enumerate(batches):
                if max_batches is not None and i >= max_batches:
                    break
                missing = [k for k in (WAYPOINTS, SCENARIO, SCENARIO_MULTI) if k not in batch]
                if missing:
                    raise TauSweepError(f"tau sweep: the batches lack {missing} (labels are needed)")
                batch = to_device(batch, device)
                feature, _ = policy.encode(batch)
                target_point = batch[TARGET_POINT]
                decision = router(feature, None)
                name = type(router).__name__
                if decision.probs is None:
                    raise TauSweepError(f"router {name} returned no probabilities")
                if decision.gate is not None or decision.topk_assignment is not None:
                    raise TauSweepError(f"router {name} gates or mixes experts; the sweep needs hard routing")
                if not torch.equal(decision.assignment, assign(decision.probs, tau)):
                    raise TauSweepError(
                        f"router {name}: its eval-mode assignment differs from assign_for_tau(probs, tau={tau}); "
                        "a sweep from stored probabilities would not reproduce its evaluations"
                    )
                size = feature.shape[0]
                if experts == "all":
                    waypoints = policy.experts(feature, target_point, None).waypoints  # [E, B, K, 2]
                    kept = torch.arange(num_experts, device=feature.device)[:, None].expand(-1, size)
                else:  # fallback (tau -> -inf) and confident (tau -> +inf) choice, one bank call for both
                    kept = torch.stack([assign(decision.probs, -math.inf), assign(decision.probs, math.inf)])
                    out = policy.experts(feature.repeat(2, 1), target_point.repeat(2, 1), kept.reshape(-1))
                    waypoints = out.waypoints.view(2, size, *out.waypoints.shape[1:])
                predicted = router.predicted_scenario(decision)
                has_predicted = has_predicted and predicted is not None
                parts["probs"].append(decision.probs.cpu())
                parts["waypoints"].append(waypoints.cpu())
                parts["experts"].append(kept.long().cpu())
                parts["target"].append(batch[WAYPOINTS].cpu())
                parts["scenario"].append(batch[SCENARIO].long().cpu())
                parts["multi"].append(batch[SCENARIO_MULTI].bool().cpu())
                if predicted is not None:
                    parts["predicted"].append(predicted.long().cpu())
    finally:
        module.train(was_training)
    if not parts["target"]:
        raise TauSweepError("tau sweep: the data loader yielded no batches")
    # Concatenated outside inference mode: the record holds ordinary tensors.
    return RoutingRecord(
        probs=torch.cat(parts["probs"]),
        waypoints=torch.cat(parts["waypoints"], dim=1),
        experts=torch.cat(parts["experts"], dim=1),
        target=torch.cat(parts["target"]),
        scenario=torch.cat(parts["scenario"]),
        scenario_multi=torch.cat(parts["multi"]),
        predicted=torch.cat(parts["predicted"]) if has_predicted else None,
        expert_names=list(router.expert_names),
        router_name=type(router).__name__,
        tau=tau,
        assign_for_tau=assign,
    )


def metrics_for_tau(
    record: RoutingRecord, tau: float, expert_names: Sequence[str] | None = None
) -> dict[str, Any]:
    """The open-loop figures of an evaluation with threshold ``tau``: the dict ``metrics_dict`` produces.

    Same metric classes as :class:`~moedrive.training.module.MoEDriveModule`'s test loop, fed with the routed
    trajectory, the assignment and the (tau-independent) predicted subset; ``tau`` is set in the result.
    """
    names = list(record.expert_names if expert_names is None else expert_names)
    if len(names) != len(record.expert_names):
        raise TauSweepError(f"{len(names)} expert names for a record of {len(record.expert_names)} experts")
    l2 = WaypointL2(num_waypoints=int(record.target.shape[1]))
    routing = RoutingStats(len(names), num_subsets=int(record.scenario_multi.shape[1]))
    with torch.no_grad():
        assignment = record.assignment(tau)
        l2.update(record.select(assignment), record.target)
        routing.update(assignment, record.scenario, record.scenario_multi, record.predicted)
        values = routing.compute()
        result = metrics_dict(
            l2.compute(),
            values,
            names,
            bool(values["has_accuracy"]),
            num_samples=int(l2.count.item()),
        )
    result["tau"] = float(tau)
    return result


def tau_key(tau: float) -> str:
    """The results key of a threshold: ``"0.0"``, ``"0.5"``, ``"1.0"``, ``"0.25"``."""
    return str(float(tau))


def sweep(
    record: RoutingRecord, taus: Iterable[float] = DEFAULT_TAUS, progress: bool = False
) -> dict[str, dict[str, Any]]:
    """``{tau_key(tau): metrics_for_tau(record, tau)}`` for each threshold, in the given order."""
    taus = [float(t) for t in taus]
    keys = [tau_key(t) for t in taus]
    if len(set(keys)) != len(keys):
        raise TauSweepError(f"duplicate thresholds in {keys}")
    if progress:
        from tqdm.auto import tqdm

        taus = tqdm(taus, desc="tau-sweep: thresholds", unit="tau")  # type: ignore[assignment]
    return {tau_key(t): metrics_for_tau(record, t) for t in taus}

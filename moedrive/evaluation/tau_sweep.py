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

Plots: :func:`plot_metrics_vs_tau` and :func:`plot_utilization_vs_tau`. The ``moedrive tau-sweep`` command
(:mod:`moedrive.cli.tau_sweep`) wires this to a checkpoint and the test split; see ``docs/tau_sweep.md``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from moedrive.evaluation.figures import save_figure
from moedrive.models.routers import ThresholdRouter, normalized_entropy
from moedrive.subsets import EXPERT_COLOURS as SCENE_EXPERT_COLOURS
from moedrive.subsets import SUBSET_TITLES
from moedrive.training.metrics import RoutingStats, WaypointL2, metrics_dict
from moedrive.types import SCENARIO, SCENARIO_MULTI, TARGET_POINT, WAYPOINTS, Batch, to_device

DEFAULT_TAUS: tuple[float, ...] = tuple(round(0.1 * i, 1) for i in range(11))
"""The paper's grid: 0.0 to 1.0 in steps of 0.1."""

EXPERT_SETS = ("candidates", "all")

GLOBAL_COLOUR = "#7f7f7f"
EXPERT_COLOURS = {  # hex of the paper's Fig. 6 scene-expert colours (moedrive.subsets.EXPERT_COLOURS)
    name: "#{:02x}{:02x}{:02x}".format(*rgb) for name, rgb in SCENE_EXPERT_COLOURS.items() if name != "global"
}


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


# -- reporting ----------------------------------------------------------------------------------------------
def _ordered(results: Mapping[str, Mapping[str, Any]]) -> list[tuple[float, Mapping[str, Any]]]:
    return sorted(((float(m.get("tau", k)), m) for k, m in results.items()), key=lambda x: x[0])


def _expert_names(results: Mapping[str, Mapping[str, Any]]) -> list[str]:
    first = next(iter(results.values()))
    return list(first["expert_utilization"])  # the router's order: the Global Expert first


def _title(name: str) -> str:
    return SUBSET_TITLES.get(name, name)


def _num(value: float | None) -> float:
    return float("nan") if value is None else float(value)


def markdown_table(results: Mapping[str, Mapping[str, Any]], title: str | None = None) -> str:
    """tau | Avg. L2 | router accuracy (strict, any label) | Global Expert % | each scene expert %."""
    names = _expert_names(results)
    global_name, scenes = names[0], names[1:]

    def pct(value: float | None) -> str:
        return "-" if value is None else f"{100 * value:.2f}"

    head = (
        "| tau | Avg. L2 (m) | Router acc. (%) | Router acc. any (%) | Global Expert (%) | "
        + " | ".join(f"{_title(n)} (%)" for n in scenes)
        + " |"
    )
    sep = "|" + "---|" * (5 + len(scenes))
    ordered = _ordered(results)
    best = min(ordered, key=lambda x: x[1]["l2_avg"])[0]
    rows = []
    for tau, m in ordered:
        util = m["expert_utilization"]
        l2 = f"{m['l2_avg']:.4f}"
        if tau == best:
            l2 = f"**{l2}**"
        cells = [tau_key(tau), l2, pct(m.get("router_accuracy")), pct(m.get("router_accuracy_any"))]
        cells += [pct(util.get(global_name))] + [pct(util.get(n)) for n in scenes]
        rows.append("| " + " | ".join(cells) + " |")
    lines = [f"# {title}", ""] if title else []
    lines += [head, sep, *rows, ""]
    lines.append(
        f"Lowest Avg. L2 at tau = {best:g} (bold). U(x) >= tau routes to the Global Expert, so tau = 0 is the "
        "Global Expert alone; router accuracy (argmax scene prediction) does not depend on tau. "
        f"{next(iter(results.values()))['num_samples']} samples."
    )
    return "\n".join(lines) + "\n"


def plot_metrics_vs_tau(results: Mapping[str, Mapping[str, Any]], path: str | Path) -> Path:
    """PNG: Avg. L2 (and per horizon) vs tau; Global Expert utilisation and router accuracy vs tau."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ordered = _ordered(results)
    taus = [t for t, _ in ordered]
    global_name = _expert_names(results)[0]
    fig, (ax_l2, ax_route) = plt.subplots(1, 2, figsize=(11, 4.2))

    ax_l2.plot(taus, [m["l2_avg"] for _, m in ordered], "o-", color="black", lw=2, label="Avg. L2")
    horizons = list(ordered[0][1]["l2"])
    for h in horizons:
        ax_l2.plot(taus, [m["l2"][h] for _, m in ordered], ".--", lw=1, alpha=0.7, label=f"L2 @ {h} s")
    best_tau, best = min(ordered, key=lambda x: x[1]["l2_avg"])
    ax_l2.axvline(best_tau, color="tab:red", ls=":", lw=1, label=f"best tau = {best_tau:g}")
    ax_l2.set_xlabel("uncertainty threshold tau")
    ax_l2.set_ylabel("L2 error (m)")
    ax_l2.set_title("Open-loop L2 vs tau")
    ax_l2.legend(fontsize=8)
    ax_l2.grid(alpha=0.3)

    ax_route.plot(
        taus,
        [_num(m["expert_utilization"][global_name]) for _, m in ordered],
        "o-",
        color=GLOBAL_COLOUR,
        lw=2,
        label="Global Expert utilisation",
    )
    if ordered[0][1].get("router_accuracy") is not None:
        ax_route.plot(
            taus,
            [_num(m["router_accuracy"]) for _, m in ordered],
            "--",
            label="router accuracy, strict (tau-independent)",
        )
        ax_route.plot(
            taus,
            [_num(m["router_accuracy_any"]) for _, m in ordered],
            ":",
            label="router accuracy, any label (tau-independent)",
        )
    ax_route.set_ylim(-0.03, 1.03)
    ax_route.set_xlabel("uncertainty threshold tau")
    ax_route.set_ylabel("fraction of samples")
    ax_route.set_title("Global Expert share vs tau")
    ax_route.legend(fontsize=8)
    ax_route.grid(alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    save_figure(fig, path, dpi=120)
    plt.close(fig)
    return path


def plot_utilization_vs_tau(results: Mapping[str, Mapping[str, Any]], path: str | Path) -> Path:
    """PNG: stacked utilisation of each expert (overall) vs tau."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ordered = _ordered(results)
    taus = [t for t, _ in ordered]
    names = _expert_names(results)
    step = min((b - a for a, b in zip(taus, taus[1:])), default=0.1) or 0.1
    fig, ax = plt.subplots(figsize=(8, 4.5))
    bottom = [0.0] * len(taus)
    cycle = iter(plt.rcParams["axes.prop_cycle"].by_key()["color"])
    for i, name in enumerate(names):
        shares = [_num(m["expert_utilization"][name]) for _, m in ordered]
        shares = [0.0 if s != s else s for s in shares]
        colour = GLOBAL_COLOUR if i == 0 else EXPERT_COLOURS.get(name) or next(cycle)
        label = (
            ("Global Expert" if name == "global" else f"{name} (Global Expert)") if i == 0 else _title(name)
        )
        ax.bar(taus, shares, width=0.8 * step, bottom=bottom, color=colour, label=label, edgecolor="white")
        bottom = [b + s for b, s in zip(bottom, shares)]
    ax.set_xticks(taus)
    ax.set_xticklabels([tau_key(t) for t in taus])
    ax.set_ylim(0, 1)
    ax.set_xlabel("uncertainty threshold tau")
    ax.set_ylabel("expert utilisation (fraction of samples)")
    ax.set_title("Expert utilisation vs tau")
    ax.legend(fontsize=8, loc="center left", bbox_to_anchor=(1.0, 0.5))
    fig.tight_layout()
    path = Path(path)
    save_figure(fig, path, dpi=120)
    plt.close(fig)
    return path


def write_sweep(
    results: Mapping[str, Mapping[str, Any]], out_dir: str | Path, title: str | None = None
) -> dict[str, Path]:
    """Write ``tau_sweep.json``, ``tau_sweep.md``, ``metrics_vs_tau.png`` and ``utilization_vs_tau.png``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        "json": out / "tau_sweep.json",
        "markdown": out / "tau_sweep.md",
        "metrics_plot": out / "metrics_vs_tau.png",
        "utilization_plot": out / "utilization_vs_tau.png",
    }
    from moedrive.runs import atomic_write_text

    # each file atomically (moedrive.runs): a full disk keeps the previous one and raises FileWriteError
    atomic_write_text(paths["json"], json.dumps(dict(results), indent=2) + "\n", what="tau sweep")
    atomic_write_text(paths["markdown"], markdown_table(results, title), what="tau sweep table")
    plot_metrics_vs_tau(results, paths["metrics_plot"])
    plot_utilization_vs_tau(results, paths["utilization_plot"])
    return paths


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

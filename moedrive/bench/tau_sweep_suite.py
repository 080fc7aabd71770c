"""``tau_sweep``: one routing pass + 11 thresholds vs one plain evaluation pass over the same loader."""

from __future__ import annotations

from typing import Any

import torch

from moedrive.bench.rows import Log, Row, Settings, rows_vs_baseline, timed
from moedrive.bench.setups import EMBEDDED, calibrate_router, model_configs


def tau_sweep_suite(settings: Settings, log: Log) -> list[Row]:
    """(e) collect_routing_pass + metrics_for_tau for 11 thresholds vs one plain evaluation pass (same loader)."""
    from torch.utils.data import DataLoader

    from moedrive.data.synthetic import SyntheticConfig, SyntheticDrivingDataset
    from moedrive.evaluation import tau_sweep
    from moedrive.training.metrics import RoutingStats, WaypointL2, metrics_dict
    from moedrive.training.module import MoEDriveModule
    from moedrive.types import SCENARIO, SCENARIO_MULTI, WAYPOINTS

    cfg = model_configs(["geminus"], EMBEDDED.encoder)["geminus"]
    torch.manual_seed(settings.seed)
    module = MoEDriveModule(model=cfg).eval()
    data = SyntheticDrivingDataset(
        SyntheticConfig(
            num_samples={"val": settings.tau_samples},
            image_size=list(EMBEDDED.image_size),
            seed=settings.seed,
        ),
        "val",
    )
    loader = DataLoader(data, batch_size=settings.tau_batch, shuffle=False, num_workers=0)
    with torch.inference_mode():
        feature = module.policy.encode(next(iter(loader)))[0]
    calibrate_router(module.policy, feature)
    policy = module.policy
    taus = tau_sweep.DEFAULT_TAUS

    def one_pass() -> dict[str, Any]:
        """What ``moedrive test`` computes per evaluation: policy in eval mode + the open-loop metrics."""
        l2, routing = WaypointL2(), RoutingStats(len(policy.expert_names))
        with torch.inference_mode():
            for batch in loader:
                out = policy(batch)
                l2.update(out.waypoints, batch[WAYPOINTS])
                predicted = policy.router.predicted_scenario(out.routing)
                routing.update(
                    out.routing.assignment, batch[SCENARIO], batch[SCENARIO_MULTI].bool(), predicted
                )
            values = routing.compute()
            return metrics_dict(
                l2.compute(), values, policy.expert_names, bool(values["has_accuracy"]), int(l2.count.item())
            )

    def sweep_pass() -> dict[float, dict[str, Any]]:
        record = tau_sweep.collect_routing_pass(module, loader)
        return {tau: tau_sweep.metrics_for_tau(record, tau) for tau in taus}

    plain, swept = one_pass(), sweep_pass()
    agree = abs(plain["l2_avg"] - swept[0.5]["l2_avg"]) <= 1e-4 * max(1.0, abs(plain["l2_avg"]))
    cases = {"one_pass": one_pass, "sweep_11": sweep_pass}
    log(f"tau sweep: {settings.tau_samples} samples, {len(taus)} thresholds, {settings.tau_rounds} rounds")
    timings = timed(settings, cases, settings.tau_rounds, log=log, what="tau sweep")
    note = f"{len(taus)} taus; sweep at tau=0.5 {'matches' if agree else 'DIFFERS FROM'} the plain pass (L2)"
    return rows_vs_baseline(
        "tau_sweep",
        "embedded geminus",
        settings.tau_batch,
        timings,
        "one_pass",
        1,
        "ms/pass",
        notes={"sweep_11": note},
    )

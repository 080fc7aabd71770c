"""The LightningModule: a DrivingPolicy, its losses, optimiser and open-loop metrics.

It knows nothing of which router or experts it drives: the policy is built from config nodes, the losses from
whatever terms the router and experts produce. Constructor arguments are plain typed values so the module works
under Hydra (moedrive's CLI) and under Lightning's own ``LightningCLI`` alike, and checkpoints hold plain types
only (they load with ``torch.load(weights_only=True)``).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import lightning as L
import torch
from torch import Tensor

from moedrive.models.encoders import pretrained_weights_disabled
from moedrive.models.losses import LossWeights, compute_losses
from moedrive.models.policy import build_policy
from moedrive.models.routers import router_tau
from moedrive.plain import plain
from moedrive.training.defaults import OptimizerConfig
from moedrive.training.metrics import RoutingStats, WaypointL2, metrics_dict
from moedrive.types import SCENARIO, SCENARIO_MULTI, WAYPOINTS, Batch, PolicyOutput

DEFAULT_OPTIMIZER: dict[str, Any] = dataclasses.asdict(OptimizerConfig())


class MoEDriveModule(L.LightningModule):
    """Trains and evaluates a routed driving policy.

    Args:
        model: the policy's config (``image_encoder``, ``measurement_encoder``, ``router``, ``experts`` nodes
            with a registered ``name`` each, plus ``join``, ``speed_head``, ``speed_dropout``); see
            :func:`~moedrive.models.policy.build_policy`.
        loss: loss weights (see :class:`~moedrive.models.losses.LossWeights`); paper values by default. The
            router's auxiliary terms are weighted by the router's own config (``model.router.*_weight``).
        optimizer: ``lr``, ``weight_decay``, ``lr_milestones`` (epochs), ``lr_gamma``; paper values by default.
        runtime: ``channels_last``, ``bf16``, ``compile`` for the image encoder (see moedrive.models.acceleration).
    """

    def __init__(
        self,
        model: dict[str, Any],
        loss: dict[str, float] | None = None,
        optimizer: dict[str, Any] | None = None,
        runtime: dict[str, Any] | None = None,
    ) -> None:
        super().__init__()
        model, loss, optimizer = plain(model), plain(loss or {}), plain(optimizer or {})
        runtime = plain(runtime or {})
        unknown = sorted(set(optimizer) - set(DEFAULT_OPTIMIZER))
        if unknown:
            raise ValueError(f"unknown optimizer option(s) {unknown}; known: {sorted(DEFAULT_OPTIMIZER)}")
        self.save_hyperparameters({"model": model, "loss": loss, "optimizer": optimizer, "runtime": runtime})
        self.policy = build_policy(model)
        if any(runtime.values()):  # channels-last / bf16 autocast / torch.compile of the image encoder
            from moedrive.models.acceleration import apply_runtime

            apply_runtime(self.policy, runtime)
        self.loss_weights = LossWeights.from_dict(loss)
        self.optimizer_config = {**DEFAULT_OPTIMIZER, **optimizer}
        names = self.policy.expert_names
        self.val_l2, self.test_l2 = WaypointL2(), WaypointL2()
        self.val_routing, self.test_routing = RoutingStats(len(names)), RoutingStats(len(names))
        self.last_metrics: dict[str, dict[str, Any]] = {}

    @classmethod
    def load_from_checkpoint(cls, *args: Any, **kwargs: Any) -> Any:  # type: ignore[override]
        """Lightning's loader, without fetching the image encoder's pretrained weights (the checkpoint has them)."""
        with pretrained_weights_disabled():
            return super().load_from_checkpoint(*args, **kwargs)

    @property
    def expert_names(self) -> list[str]:
        return self.policy.expert_names

    def forward(self, batch: Batch, all_experts: bool = False) -> PolicyOutput:
        return self.policy(batch, all_experts=all_experts)

    # -- training -------------------------------------------------------------------------------------------
    def training_step(self, batch: Batch, batch_idx: int) -> Tensor:
        output = self.policy(batch)
        losses = compute_losses(output, batch, self.policy.router, self.loss_weights)
        batch_size = batch[WAYPOINTS].shape[0]
        self.log_dict(
            {f"train/{k}": v.detach() for k, v in losses.items()},
            on_step=True,
            on_epoch=False,
            batch_size=batch_size,
            prog_bar=False,
        )
        self.log("loss", losses["loss"].detach(), prog_bar=True, batch_size=batch_size, logger=False)
        return losses["loss"]

    def configure_optimizers(self) -> Any:
        cfg = self.optimizer_config
        # fused Adam: one kernel for all parameters (4x cheaper steps for six experts' weights)
        optimizer = torch.optim.Adam(
            self.parameters(), lr=cfg["lr"], weight_decay=cfg["weight_decay"], fused=True
        )
        scheduler = torch.optim.lr_scheduler.MultiStepLR(
            optimizer, milestones=list(cfg["lr_milestones"]), gamma=cfg["lr_gamma"]
        )
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "epoch"}}

    # -- evaluation -----------------------------------------------------------------------------------------
    def _evaluate(self, batch: Batch, l2: WaypointL2, routing: RoutingStats) -> None:
        output = self.policy(batch)
        l2.update(output.waypoints, batch[WAYPOINTS])
        predicted = self.policy.router.predicted_scenario(output.routing)
        routing.update(output.routing.assignment, batch[SCENARIO], batch[SCENARIO_MULTI].bool(), predicted)

    def _finish(self, stage: str, l2: WaypointL2, routing: RoutingStats) -> None:
        routing_values = routing.compute()
        result = metrics_dict(
            l2.compute(),
            routing_values,
            self.expert_names,
            bool(routing_values["has_accuracy"]),
            num_samples=int(routing_values["num_samples"].item()),
        )
        tau = router_tau(self.policy.router)  # None unless the router is a ThresholdRouter
        result.update(
            {"stage": stage, "epoch": int(self.current_epoch), "global_step": int(self.global_step)}
        )
        result["tau"] = tau
        self.last_metrics[stage] = result
        scalars = {f"{stage}/l2_avg": result["l2_avg"]}
        scalars.update({f"{stage}/l2_{h}": v for h, v in result["l2"].items()})
        if result["router_accuracy"] is not None:
            scalars[f"{stage}/router_accuracy"] = result["router_accuracy"]
        self.log_dict(scalars, prog_bar=stage == "val", sync_dist=False)
        l2.reset()
        routing.reset()

    def validation_step(self, batch: Batch, batch_idx: int) -> None:
        self._evaluate(batch, self.val_l2, self.val_routing)

    def on_validation_epoch_end(self) -> None:
        self._finish("val", self.val_l2, self.val_routing)

    def test_step(self, batch: Batch, batch_idx: int) -> None:
        self._evaluate(batch, self.test_l2, self.test_routing)

    def on_test_epoch_end(self) -> None:
        self._finish("test", self.test_l2, self.test_routing)

    def predict_step(self, batch: Batch, batch_idx: int) -> dict[str, Tensor]:
        output = self.policy(batch)
        result = {"waypoints": output.waypoints, "assignment": output.routing.assignment}
        if output.routing.uncertainty is not None:
            result["uncertainty"] = output.routing.uncertainty
        if output.routing.probs is not None:
            result["probs"] = output.routing.probs
        return result

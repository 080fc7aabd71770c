"""DrivingPolicy: encoders + TCP join + router + expert bank + speed head, composed from registered parts."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor, nn

from moedrive.models.encoders import ImageEncoder, MeasurementEncoder
from moedrive.models.experts import ExpertBank
from moedrive.models.routers import Router
from moedrive.registry import ENCODERS, EXPERTS, ROUTERS
from moedrive.types import (
    COMMAND,
    IMAGE,
    SCENARIO,
    SPEED,
    TARGET_POINT,
    Batch,
    ExpertOutput,
    PolicyOutput,
)


def _mlp(dims: list[int], dropout_before_last_relu: float | None = None) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2:
            if dropout_before_last_relu and i == len(dims) - 3:
                layers.append(nn.Dropout(dropout_before_last_relu))
            layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class DrivingPolicy(nn.Module):
    """A TCP-style monocular trajectory planner with a routed bank of experts.

    Args:
        image_encoder: config node of a registered image encoder (``name`` + options).
        measurement_encoder: config node of a registered measurement encoder.
        router: config node of a registered router.
        experts: config node of a registered expert bank.
        join: widths of TCP's join MLP after cat(image, measurement); the last is the planner feature size.
        speed_head: hidden widths of the speed head on the image feature (TCP: 256, 256 with dropout 0.5).
        speed_dropout: dropout of the speed head.
    """

    def __init__(
        self,
        image_encoder: Mapping[str, Any],
        measurement_encoder: Mapping[str, Any],
        router: Mapping[str, Any],
        experts: Mapping[str, Any],
        join: list[int] | tuple[int, ...] = (512, 512, 256),
        speed_head: list[int] | tuple[int, ...] = (256, 256),
        speed_dropout: float = 0.5,
    ) -> None:
        super().__init__()
        self.image_encoder: ImageEncoder = ENCODERS.build(image_encoder)
        self.measurement_encoder: MeasurementEncoder = ENCODERS.build(measurement_encoder)
        if not isinstance(self.image_encoder, ImageEncoder):
            raise TypeError(f"model.image_encoder {image_encoder.get('name')!r} is not an image encoder")
        if not isinstance(self.measurement_encoder, MeasurementEncoder):
            raise TypeError(
                f"model.measurement_encoder {measurement_encoder.get('name')!r} is not a measurement encoder"
            )
        join_in = self.image_encoder.out_dim + self.measurement_encoder.out_dim
        # TCP's join: every layer followed by ReLU, the planner feature included.
        self.join = nn.Sequential(_mlp([join_in, *join]), nn.ReLU(inplace=True))
        self.feature_dim = int(join[-1])
        self.router: Router = ROUTERS.build(router, input_dim=self.feature_dim)
        self.experts: ExpertBank = EXPERTS.build(
            experts, names=self.router.expert_names, input_dim=self.feature_dim
        )
        self.speed_head = _mlp(
            [self.image_encoder.out_dim, *speed_head, 1], dropout_before_last_relu=speed_dropout
        )

    @property
    def expert_names(self) -> list[str]:
        return self.router.expert_names

    def encode(self, batch: Batch) -> tuple[Tensor, Tensor]:
        """(planner feature [B, D], image feature [B, F])."""
        image_feature = self.image_encoder(batch[IMAGE])
        measurement = self.measurement_encoder(batch[SPEED], batch[TARGET_POINT], batch[COMMAND])
        return self.join(torch.cat([image_feature, measurement], dim=1)), image_feature

    def forward(self, batch: Batch, all_experts: bool = False) -> PolicyOutput:
        """Route and decode.

        In training mode each sample runs its routed expert(s) plus every dense expert (the Global Expert); in
        eval mode only the routed expert runs. ``all_experts`` additionally decodes with every expert.
        """
        feature, image_feature = self.encode(batch)
        target_point = batch[TARGET_POINT]
        decision = self.router(feature, batch.get(SCENARIO) if self.training else None)

        waypoints = None
        routed: ExpertOutput | None = None
        for index, gate in decision.slots():
            out = self.experts(feature, target_point, index)
            weighted = out.waypoints if gate is None else out.waypoints * gate[:, None, None]
            waypoints = weighted if waypoints is None else waypoints + weighted
            routed = routed or out
        assert waypoints is not None and routed is not None

        dense = {}
        if self.training:
            for expert in self.router.dense_experts:
                # An int index is the bank's constant-expert fast path (that expert's weights, no gather/sort).
                index = (
                    expert
                    if isinstance(self.experts, ExpertBank)
                    else torch.full_like(decision.assignment, expert)
                )
                dense[expert] = self.experts(feature, target_point, index)
        speed = self.speed_head(image_feature).squeeze(-1) if self.training else None
        return PolicyOutput(
            waypoints=waypoints,
            routing=decision,
            routed=routed,
            speed=speed,
            dense=dense,
            all_experts=self.experts(feature, target_point, None) if all_experts else None,
            feature=feature,
        )

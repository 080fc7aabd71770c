"""DrivingPolicy: encoders + (shared join) + router + expert bank + speed head, composed from registered parts.

Where TCP's join MLP (F 1128 -> 512 -> 512 -> 256) lives is a matter of composition, not of a flag:

- paper layout (``model/join=per_expert``, every paper experiment's default): the policy's ``join`` is empty, the
  router reads F, and each expert owns its join (``model.experts.join: [512, 512, 256]``): an expert is a whole
  trajectory planner (GEMINUS III.B), 1,700,355 parameters at the paper configuration;
- shared join (``model/join=shared``): the policy's ``join`` maps F to the 256-d planner feature the router and
  every expert read; experts are the GRU decoder and heads only (728,323 parameters each).

The policy applies whatever ``join`` widths it is given (none: the identity) and hands its feature to the router
and the bank, which applies whatever layers its config lists. Both layouts with one expert are TCP's trajectory
branch, 23,838,124 parameters with ResNet-34.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor, nn

from moedrive.models.encoders import ImageEncoder, MeasurementEncoder
from moedrive.models.experts import ExpertBank
from moedrive.models.routers import Router
from moedrive.plain import plain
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
        join: widths of a join MLP shared by router and experts after cat(image, measurement) (TCP's: 512, 512,
            256); empty: the router and experts read F itself (the paper layout, each expert with its own join).
        speed_head: hidden widths of the speed head on the image feature (TCP: 256, 256 with dropout 0.5).
        speed_dropout: dropout of the speed head.
        init_from: a SingleExpert checkpoint (``moedrive convert tcp``'s) to start from: encoders, speed head and
            every expert from it, the router fresh (:mod:`moedrive.models.tcp_init`); None (default): as built.
            Ignored, like pretrained weights, when the policy is rebuilt to load a checkpoint.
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
        init_from: str | None = None,
    ) -> None:
        super().__init__()
        check_policy_values(join, speed_head, speed_dropout)
        from moedrive.models.encoders import pretrained_weights_disabled, pretrained_weights_enabled

        initialise = bool(init_from) and pretrained_weights_enabled()
        if initialise:  # the image encoder's weights come from init_from: no ImageNet download or file
            with pretrained_weights_disabled():
                self.image_encoder: ImageEncoder = ENCODERS.build(image_encoder)
        else:
            self.image_encoder = ENCODERS.build(image_encoder)
        self.measurement_encoder: MeasurementEncoder = ENCODERS.build(measurement_encoder)
        if not isinstance(self.image_encoder, ImageEncoder):
            raise TypeError(f"model.image_encoder {image_encoder.get('name')!r} is not an image encoder")
        if not isinstance(self.measurement_encoder, MeasurementEncoder):
            raise TypeError(
                f"model.measurement_encoder {measurement_encoder.get('name')!r} is not a measurement encoder"
            )
        join_in = self.image_encoder.out_dim + self.measurement_encoder.out_dim
        # TCP's join: every layer followed by ReLU, the planner feature included; no widths: the identity.
        self.join = nn.Sequential(_mlp([join_in, *join]), nn.ReLU(inplace=True)) if join else nn.Sequential()
        self.feature_dim = int(join[-1]) if join else int(join_in)
        """Width of the feature the router and the expert bank read (F, or the shared join's output)."""
        self.router: Router = ROUTERS.build(router, input_dim=self.feature_dim)
        self.experts: ExpertBank = EXPERTS.build(
            experts, names=self.router.expert_names, input_dim=self.feature_dim
        )
        self.speed_head = _mlp(
            [self.image_encoder.out_dim, *speed_head, 1], dropout_before_last_relu=speed_dropout
        )
        self.init_report = None
        if initialise:
            from moedrive.models.tcp_init import init_from_single_expert

            self.init_report = init_from_single_expert(self, str(init_from))

    @property
    def expert_names(self) -> list[str]:
        return self.router.expert_names

    def encode(self, batch: Batch) -> tuple[Tensor, Tensor]:
        """(the feature router and experts read [B, D] (F or the shared join's output), image feature [B, I])."""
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


# ---------------------------------------------------------------------------------------------------------------
def check_policy_values(join: Sequence[int], speed_head: Sequence[int], speed_dropout: float) -> None:
    """The policy's own values (its parts check theirs); errors name the key."""
    for key, widths in (("join", join), ("speed_head", speed_head)):
        if any(not isinstance(w, int) or isinstance(w, bool) or w <= 0 for w in widths):
            raise ValueError(f"model.{key}={list(widths)!r}: widths must be positive integers")
    if not 0.0 <= float(speed_dropout) < 1.0:
        raise ValueError(f"model.speed_dropout={speed_dropout!r}: must lie in [0, 1)")


def build_policy(model_cfg: Mapping[str, Any], pretrained: bool = True) -> DrivingPolicy:
    """A :class:`DrivingPolicy` from a model config node (``cfg.model``, or a checkpoint's ``hparams["model"]``).

    ``pretrained=False`` skips the image encoder's pretrained weights (no download, no file read): use it when
    the weights come from a checkpoint loaded right after, or only the architecture matters.
    """
    from moedrive.models.encoders import pretrained_weights_disabled

    cfg = plain(model_cfg)
    if pretrained:
        return DrivingPolicy(**cfg)
    with pretrained_weights_disabled():
        return DrivingPolicy(**cfg)


_POLICY_KEYS = {
    "image_encoder",
    "measurement_encoder",
    "router",
    "experts",
    "join",
    "speed_head",
    "speed_dropout",
    "init_from",
}


def validate_model_config(model_cfg: Mapping[str, Any], image_size: Sequence[int] | None = None) -> None:
    """Check a model config without building it (no backbone weights, no memory): raise ValueError naming the key.

    Covers each part's own value checks (its config dataclass: e.g. ``model.router.tau`` >= 0,
    ``model.experts.num_waypoints`` > 0), the widths the parts must agree on (the experts' GRU hidden size vs
    the planner feature), and, given the data's ``image_size`` ``[H, W]``, whether the image backbone takes that
    size (its total stride; a meta-device forward for the rest), and that pretrained weights can be had (the
    ``weights_path`` file exists, or timm's cache / hub is reachable). Unknown part names or options raise
    :class:`~moedrive.registry.RegistryError`, as building would.
    """
    from moedrive.models.encoders import TimmImageEncoderConfig, check_image_size, check_weights_source

    cfg = plain(model_cfg)
    unknown = sorted(set(cfg) - _POLICY_KEYS)
    if unknown:
        raise ValueError(f"model: unknown key(s) {unknown}; known: {sorted(_POLICY_KEYS)}")
    for key in ("image_encoder", "measurement_encoder", "router", "experts"):
        if not isinstance(cfg.get(key), Mapping):
            raise ValueError(f"model.{key}: missing or not a mapping (got {cfg.get(key)!r})")
    join = list(cfg.get("join", (512, 512, 256)) or [])
    check_policy_values(join, cfg.get("speed_head", (256, 256)), cfg.get("speed_dropout", 0.5))

    _, image_config = ENCODERS.config_from(cfg["image_encoder"])
    _, measurement_config = ENCODERS.config_from(cfg["measurement_encoder"])
    ROUTERS.config_from(cfg["router"])  # the router's own value checks (its dataclass)
    _, experts_config = EXPERTS.config_from(cfg["experts"])

    image_dim: int | None = None
    init_from = cfg.get("init_from")
    from moedrive.models.encoders import pretrained_weights_enabled

    if init_from is not None and pretrained_weights_enabled():
        from moedrive.models.tcp_init import check_init_from

        check_init_from(init_from)
    if isinstance(image_config, TimmImageEncoderConfig):
        if init_from is None:  # with init_from the backbone's weights come from that checkpoint
            check_weights_source(
                image_config
            )  # offline without a weights file: one line now, not at the Trainer
        if image_size is not None:
            image_dim = check_image_size(image_config, image_size)
        elif image_config.num_features > 0:
            image_dim = int(image_config.num_features)
    measurement_dim = getattr(measurement_config, "hidden", None)
    if join:
        feature_dim: int | None = int(join[-1])
    elif image_dim is not None and isinstance(measurement_dim, int):
        feature_dim = image_dim + measurement_dim
    else:
        feature_dim = None  # a plugin encoder: its width is known once built
    if feature_dim is not None and hasattr(experts_config, "hidden") and hasattr(experts_config, "join"):
        from moedrive.models.experts.gru import check_planner_dims

        check_planner_dims(experts_config, feature_dim)


def parameter_summary(policy: DrivingPolicy) -> dict[str, Any]:
    """Parameter counts per part, per expert, and the router's input width (``moedrive summary``).

    ``parts`` sums to ``total``; ``experts`` splits the bank's count by expert name (with a ``lora`` bank the
    base expert is the shared planner and every other expert its adapters).
    """

    def count(module: nn.Module) -> int:
        return sum(p.numel() for p in module.parameters())

    parts = {
        "image_encoder": count(policy.image_encoder),
        "measurement_encoder": count(policy.measurement_encoder),
    }
    if count(policy.join):
        parts["join"] = count(policy.join)
    parts["router"] = count(policy.router)
    parts["experts"] = count(policy.experts)
    parts["speed_head"] = count(policy.speed_head)
    counts = getattr(policy.experts, "parameter_counts", None)
    if callable(counts):
        experts, shared = counts()
        if shared:
            parts["experts"] -= shared
            parts["experts_shared"] = shared
    else:  # a plugin bank without a per-expert split: the bank as one
        experts = {"(bank)": parts["experts"]}
    total = count(policy)
    assert sum(parts.values()) == total, (parts, total)
    return {
        "total": total,
        "parts": parts,
        "experts": dict(experts),
        "router_input_dim": int(policy.feature_dim),
    }

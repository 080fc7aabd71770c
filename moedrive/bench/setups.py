"""The benchmarked policies: the five ablations composed from ``conf/`` exactly as ``moedrive fit`` would, and
the inputs they run on.

Randomly initialised routers send every sample of a batch to the same expert (a random classifier sees nearly the
same feature for every image), which would make a batch of 96 cost what one expert costs and flatter every MoE.
:func:`calibrate_router` therefore sets the router's last linear layer so that, on the benchmark batch, routing
spreads over the experts as a trained router's does (GEMINUS: about one sample in six to the Global Expert); the
router still computes exactly what it computes in a trained model, only with other weights.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from moedrive.models.losses import compute_losses
from moedrive.models.policy import DrivingPolicy
from moedrive.models.routers import normalized_entropy, router_tau
from moedrive.types import Batch

ABLATIONS: tuple[str, ...] = ("single_expert", "vanilla_moe", "scenario_moe", "geminus", "geminus_lora")
"""``conf/experiment/*`` names, the baseline first."""
BASELINE = "single_expert"


@dataclass(frozen=True)
class Setup:
    """An encoder configuration and the image size it runs on."""

    name: str
    encoder: str
    """``conf/model/image_encoder`` option."""
    image_size: tuple[int, int]

    @property
    def short(self) -> str:
        return f"{self.name} {self.image_size[0]}x{self.image_size[1]}"

    @property
    def label(self) -> str:
        return f"{self.name} ({self.encoder}, {self.image_size[0]}x{self.image_size[1]})"


PAPER = Setup("paper", "resnet34", (256, 900))
EMBEDDED = Setup("embedded", "small", (64, 128))


def model_configs(experiments: Iterable[str], encoder: str) -> dict[str, dict[str, Any]]:
    """``cfg.model`` of each experiment composed from ``conf/`` with ``model/image_encoder=<encoder>``."""
    import warnings

    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from omegaconf import OmegaConf

    from moedrive.cli.config_groups import config_dir, register_parts_with_hydra

    register_parts_with_hydra()  # the structured schemas conf/config.yaml names (schema/loss, schema/optimizer)
    if GlobalHydra.instance().is_initialized():
        GlobalHydra.instance().clear()
    configs = {}
    with (
        warnings.catch_warnings(),
        initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"),
    ):
        warnings.filterwarnings("ignore", message=".*validated against ConfigStore schema.*")
        for name in experiments:
            cfg = compose(
                config_name="config", overrides=[f"experiment={name}", f"model/image_encoder={encoder}"]
            )
            model = OmegaConf.to_container(cfg.model, resolve=True)
            if model["image_encoder"].get("pretrained"):  # speed only: random weights, nothing to download
                model["image_encoder"]["pretrained"] = False
            configs[name] = model
    return configs  # type: ignore[return-value]


def build_policies(
    setup: Setup, experiments: Iterable[str] = ABLATIONS, seed: int = 0
) -> dict[str, DrivingPolicy]:
    """One eval-mode policy per experiment; every policy gets the same encoder weights (same seed)."""
    policies = {}
    for name, cfg in model_configs(experiments, setup.encoder).items():
        torch.manual_seed(seed)
        policies[name] = DrivingPolicy(**cfg).eval()
    return policies


def synthetic_batch(size: int, image_size: tuple[int, int], seed: int = 0, teacher: bool = True) -> Batch:
    """``size`` samples of moedrive's synthetic data (scenario cues in the image, labels, waypoints)."""
    from moedrive.data.synthetic import SyntheticConfig, SyntheticDrivingDataset

    data = SyntheticDrivingDataset(
        SyntheticConfig(num_samples={"val": size}, image_size=list(image_size), seed=seed, teacher=teacher),
        "val",
    )
    samples = [data[i] for i in range(size)]
    return {k: torch.stack([s[k] for s in samples]) for k in samples[0]}


def slice_batch(batch: Batch, size: int) -> Batch:
    return {k: v[:size] for k, v in batch.items()}


def _last_linear(router: nn.Module) -> nn.Linear | None:
    layers = [m for m in router.modules() if isinstance(m, nn.Linear)]
    return layers[-1] if layers else None


@torch.no_grad()
def calibrate_router(policy: DrivingPolicy, feature: Tensor, global_share: float = 1 / 6) -> dict[str, float]:
    """Set the router's last linear layer so routing on ``feature`` (planner features) spreads over experts.

    The layer becomes a scaled projection on the top principal directions of its own inputs, so the argmax is
    spread evenly; for a threshold router the scale is chosen so that ``global_share`` of the samples fall back to
    the Global Expert. Returns the resulting expert utilisation.
    """
    router = policy.router
    layer = _last_linear(router)
    if layer is not None:
        captured: list[Tensor] = []
        handle = layer.register_forward_hook(lambda m, i, o: captured.append(i[0].detach()))
        try:
            router(feature)
        finally:
            handle.remove()
        inputs = captured[-1].float()
        mean = inputs.mean(0)
        _, s, vh = torch.linalg.svd(inputs - mean, full_matrices=False)
        n = layer.out_features
        k = min(n, vh.shape[0])
        scale = (s[:k] / math.sqrt(max(inputs.shape[0] - 1, 1))).clamp_min(1e-6)
        directions = torch.zeros(n, inputs.shape[1])
        directions[:k] = vh[:k] / scale[:, None]  # standardised principal coordinates
        gain = 1.0
        tau = router_tau(router)
        if tau is not None:
            z = (inputs - mean) @ directions.T
            candidates = torch.logspace(-1, 2, 61)
            shares = torch.stack(
                [(normalized_entropy((g * z).softmax(-1)) >= tau).float().mean() for g in candidates]
            )
            gain = float(candidates[(shares - global_share).abs().argmin()])
        else:
            gain = 4.0
        layer.weight.copy_(gain * directions)
        layer.bias.copy_(-gain * directions @ mean)
    decision = router(feature)
    counts = torch.bincount(decision.assignment, minlength=router.num_experts).float()
    share = counts / counts.sum()
    return {name: round(float(v), 3) for name, v in zip(router.expert_names, share)}


# --- policies with a part cut out, and one training step ------------------------------------------------------
class _Constant(nn.Module):
    """Stands in for an encoder: returns a fixed output (what the head / composed measurements need)."""

    def __init__(self, value: Tensor, out_dim: int) -> None:
        super().__init__()
        self.value = value
        self.out_dim = out_dim

    def forward(self, *args: Any) -> Tensor:
        return self.value


@contextlib.contextmanager
def image_feature_fixed(policy: nn.Module, image_feature: Tensor) -> Iterator[None]:
    """The policy runs everything but its image encoder, which returns ``image_feature``."""
    encoder = policy.image_encoder
    policy.image_encoder = _Constant(image_feature, encoder.out_dim)
    try:
        yield
    finally:
        policy.image_encoder = encoder


@contextlib.contextmanager
def encode_fixed(policy: nn.Module, feature: Tensor) -> Iterator[None]:
    """``policy.encode`` returns ``feature`` (router + experts only: the head)."""
    policy.encode = lambda batch: (feature, feature)  # type: ignore[method-assign]
    try:
        yield
    finally:
        del policy.encode


def utilisation_note(policy: nn.Module, batch: Batch) -> str:
    with torch.inference_mode():
        assignment = policy(batch).routing.assignment
    counts = torch.bincount(assignment, minlength=len(policy.expert_names)).tolist()
    return "experts used " + "/".join(str(c) for c in counts)


def train_step(module: Any, optimizer: torch.optim.Optimizer, batch: Batch) -> None:
    """``MoEDriveModule.training_step`` without its ``self.log`` calls (no Trainer here): forward, GEMINUS
    losses, backward, optimiser step."""
    output = module.policy(batch)
    loss = compute_losses(output, batch, module.policy.router, module.loss_weights)["loss"]
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()

"""Encoders: an image backbone from timm and TCP's measurement encoder.

Both live in the ``encoder`` registry. An image encoder maps a uint8 RGB batch ``[B, 3, H, W]`` to a feature
vector; a measurement encoder maps (speed, target point, command one-hot) to a feature vector.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import timm
import torch
from torch import Tensor, nn

from moedrive.registry import register_encoder

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class ImageEncoder(nn.Module):
    """Base class: ``forward(image uint8 [B,3,H,W]) -> [B, out_dim]``."""

    out_dim: int


class MeasurementEncoder(nn.Module):
    """Base class: ``forward(speed [B], target_point [B,2], command [B,6]) -> [B, out_dim]``."""

    out_dim: int


class WeightsLoadError(RuntimeError):
    pass


def load_state_dict_file(path: str | Path) -> dict[str, Tensor]:
    """Read a state dict from a local ``.safetensors`` or torch file without unpickling arbitrary objects.

    Accepts a bare state dict, a Lightning checkpoint (``state_dict``) or a ``{"model": ...}`` wrapper.
    """
    path = Path(path).expanduser()
    if not path.is_file():
        raise WeightsLoadError(f"weights file {str(path)!r} does not exist")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise WeightsLoadError(
            f"could not read weights from {str(path)!r} (weights-only load): {exc}"
        ) from exc
    for key in ("state_dict", "model", "module"):
        if isinstance(obj, dict) and isinstance(obj.get(key), dict):
            obj = obj[key]
    if not isinstance(obj, dict):
        raise WeightsLoadError(f"{str(path)!r} holds a {type(obj).__name__}, not a state dict")
    return obj


@dataclass
class TimmImageEncoderConfig:
    backbone: str = "resnet34"
    """Any timm model name (``timm.list_models()``)."""
    pretrained: bool = False
    """Download timm's weights (needs internet). Offline, point ``weights_path`` at a local file instead."""
    weights_path: str | None = None
    """Local ``.safetensors`` / ``.pth`` state dict for the backbone (e.g. timm's ImageNet weights)."""
    strip_prefix: str = ""
    """Prefix to strip from the file's keys (e.g. ``image_encoder.backbone.`` for a moedrive checkpoint)."""
    num_features: int = 1000
    """Output size. TCP keeps ResNet's 1000-d classifier output as the feature; 0 uses pooled features."""
    normalize: bool = True
    """ImageNet mean/std normalisation of the uint8 input."""


@register_encoder("timm", config=TimmImageEncoderConfig)
class TimmImageEncoder(ImageEncoder):
    """A timm backbone by name; with ``num_features=1000`` and ResNet-34 this is exactly TCP's image encoder."""

    def __init__(self, config: TimmImageEncoderConfig) -> None:
        super().__init__()
        self.config = config
        try:
            self.backbone = timm.create_model(
                config.backbone, pretrained=config.pretrained, num_classes=config.num_features
            )
        except RuntimeError as exc:
            if "Unknown model" in str(exc):
                import difflib

                close = difflib.get_close_matches(config.backbone, timm.list_models(), n=3)
                raise ValueError(
                    f"unknown timm backbone {config.backbone!r}; close matches: {close}"
                ) from exc
            raise
        if config.weights_path:
            self.load_weights(config.weights_path, config.strip_prefix)
        self.out_dim = self.backbone.num_classes or self.backbone.num_features
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1) * 255.0, persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1) * 255.0, persistent=False)

    def load_weights(self, path: str | Path, strip_prefix: str = "") -> None:
        state = load_state_dict_file(path)
        if strip_prefix:
            state = {k[len(strip_prefix) :]: v for k, v in state.items() if k.startswith(strip_prefix)}
        own = self.backbone.state_dict()
        # A classifier of another size (ImageNet's 1000 classes into a 256-d feature) keeps its fresh init.
        classifier = self.backbone.get_classifier() if hasattr(self.backbone, "get_classifier") else None
        head_names = {name for name, module in self.backbone.named_modules() if module is classifier and name}
        resized = {
            k
            for k, v in state.items()
            if k in own and own[k].shape != v.shape and k.rsplit(".", 1)[0] in head_names
        }
        state = {k: v for k, v in state.items() if k not in resized}
        missing, unexpected = self.backbone.load_state_dict(state, strict=False)
        missing = [k for k in missing if k not in resized]
        if missing or unexpected:
            raise WeightsLoadError(
                f"weights {str(path)!r} do not fit timm backbone {self.config.backbone!r}: "
                f"missing {missing[:5]}{'...' if len(missing) > 5 else ''}, "
                f"unexpected {unexpected[:5]}{'...' if len(unexpected) > 5 else ''}"
            )

    def forward(self, image: Tensor) -> Tensor:
        x = image.float()
        if self.config.normalize:
            x = (x - self.mean) / self.std
        return self.backbone(x)


@dataclass
class TCPMeasurementEncoderConfig:
    hidden: int = 128
    speed_scale: float = 12.0
    """TCP feeds speed / 12."""


@register_encoder("tcp_measurement", config=TCPMeasurementEncoderConfig)
class TCPMeasurementEncoder(MeasurementEncoder):
    """state = [speed/12, target point (2), command one-hot (6)] -> Linear 128 -> ReLU -> Linear 128 -> ReLU."""

    def __init__(self, config: TCPMeasurementEncoderConfig) -> None:
        super().__init__()
        self.config = config
        self.net = nn.Sequential(
            nn.Linear(9, config.hidden),
            nn.ReLU(inplace=True),
            nn.Linear(config.hidden, config.hidden),
            nn.ReLU(inplace=True),
        )
        self.out_dim = config.hidden

    def forward(self, speed: Tensor, target_point: Tensor, command: Tensor) -> Tensor:
        state = torch.cat([speed.view(-1, 1) / self.config.speed_scale, target_point, command], dim=1)
        return self.net(state)

"""Encoders: an image backbone from timm and TCP's measurement encoder.

Both live in the ``encoder`` registry. An image encoder maps a uint8 RGB batch ``[B, 3, H, W]`` to a feature
vector; a measurement encoder maps (speed, target point, command one-hot) to a feature vector.

Pretrained weights (the paper's ImageNet ResNet-34, ``pretrained: true`` in ``conf/model/image_encoder/resnet34``)
come from ``weights_path`` (a local torchvision / timm state dict) when given, else through timm (its cache, or a
download). Whether they can be had is checked before anything is built (:func:`check_weights_source`, called by
``validate_model_config``): offline without a file, one :class:`WeightsLoadError` line says how to supply one.
Inside :func:`pretrained_weights_disabled` (a checkpoint's weights about to be loaded, a parameter count) nothing
is downloaded or read.
"""

from __future__ import annotations

import contextlib
import os
import socket
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlparse

import timm
import torch
from torch import Tensor, nn

from moedrive.checkpoints import CheckpointError, load_torch_file
from moedrive.errors import UserError
from moedrive.registry import register_encoder

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
NORMALIZE_ORDERS = ("scaled", "tcp")


class ImageEncoder(nn.Module):
    """Base class: ``forward(image uint8 [B,3,H,W]) -> [B, out_dim]``."""

    out_dim: int


class MeasurementEncoder(nn.Module):
    """Base class: ``forward(speed [B], target_point [B,2], command [B,6]) -> [B, out_dim]``."""

    out_dim: int


class WeightsLoadError(UserError):
    """Pretrained weights cannot be had (offline without a file, a file that does not fit); one line, for the user
    (a :class:`~moedrive.errors.UserError`: the CLI prints it as one ``moedrive: error:`` line)."""


_load_pretrained = True


def pretrained_weights_enabled() -> bool:
    """False inside :func:`pretrained_weights_disabled` (a checkpoint's own weights are about to be loaded)."""
    return _load_pretrained


@contextlib.contextmanager
def pretrained_weights_disabled() -> Iterator[None]:
    """Build image encoders without loading pretrained weights (``pretrained`` / ``weights_path`` ignored).

    For policies whose weights come from elsewhere: a checkpoint about to be loaded, or a parameter count
    (``moedrive summary``). Nothing is downloaded or read inside the block.
    """
    global _load_pretrained
    previous, _load_pretrained = _load_pretrained, False
    try:
        yield
    finally:
        _load_pretrained = previous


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
        obj = load_torch_file(path)
    except CheckpointError as exc:
        raise WeightsLoadError(
            f"could not read weights from {str(path)!r} (weights-only load): {exc.reason}"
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
    """Any timm model name (``timm.list_models()``), optionally with a weights tag (``resnet34.tv_in1k``)."""
    pretrained: bool = False
    """Start from ImageNet weights: ``weights_path`` when given, else timm's download (needs internet or timm's
    local cache). Offline with neither, building stops with one line saying how to supply a file."""
    weights_path: str | None = None
    """Local ``.safetensors`` / ``.pth`` state dict for the backbone (timm's or torchvision's ImageNet weights);
    read whenever given, whatever ``pretrained`` says."""
    strip_prefix: str = ""
    """Prefix to strip from the file's keys (e.g. ``image_encoder.backbone.`` for a moedrive checkpoint)."""
    num_features: int = 1000
    """Output size. TCP keeps ResNet's 1000-d classifier output as the feature; 0 uses pooled features."""
    normalize: bool = True
    """ImageNet mean/std normalisation of the uint8 input."""
    normalize_order: str = "scaled"
    """How the normalisation is computed in float32: ``scaled``, ``(x - 255 mean) / (255 std)`` (moedrive's
    default); ``tcp``, TCP's order of operations, ``(x / 255 - mean) / std`` (torchvision's ``ToTensor`` then
    ``Normalize``, as Bench2DriveZoo's TCP agent and loader do). The two differ by up to about 2.4e-7 per pixel;
    a checkpoint converted from Bench2DriveZoo's TCP (``moedrive convert tcp``) uses ``tcp``."""

    def __post_init__(self) -> None:
        if self.normalize_order not in NORMALIZE_ORDERS:
            raise ValueError(
                f"model.image_encoder.normalize_order={self.normalize_order!r}: must be one of {list(NORMALIZE_ORDERS)}"
            )


def create_backbone(config: TimmImageEncoderConfig, pretrained: bool = False) -> nn.Module:
    """``timm.create_model`` for the config; an unknown name fails with timm's close matches."""
    try:
        return timm.create_model(config.backbone, pretrained=pretrained, num_classes=config.num_features)
    except RuntimeError as exc:
        if "Unknown model" in str(exc) or "Invalid pretrained tag" in str(exc):
            import difflib

            close = difflib.get_close_matches(config.backbone.split(".")[0], timm.list_models(), n=3)
            raise ValueError(
                f"model.image_encoder.backbone={config.backbone!r}: unknown timm backbone; close matches: {close}"
            ) from exc
        raise


def _no_weights_message(backbone: str, reason: str) -> str:
    arch = backbone.split(".")[0]
    return (
        f"model.image_encoder.pretrained=true: ImageNet weights for {backbone!r} are not available ({reason}). "
        f"Supply a local file with model.image_encoder.weights_path=/path/{arch}.pth (a timm or torchvision "
        "state dict, .pth or .safetensors) or train from scratch with model.image_encoder.pretrained=false"
    )


def check_pretrained_available(backbone: nn.Module, name: str, timeout: float = 3.0) -> None:
    """Fail fast, in one line, when timm would have to download ``name``'s weights and cannot.

    Weights in timm's local cache (Hugging Face hub cache or torch hub's) need no network. Otherwise the weights'
    host must answer within ``timeout`` seconds (timm itself would retry for minutes before failing).
    """
    cfg = getattr(backbone, "pretrained_cfg", None) or {}
    hub_id, url = cfg.get("hf_hub_id"), cfg.get("url")
    if not hub_id and not url:
        raise WeightsLoadError(_no_weights_message(name, "timm lists no pretrained weights for it"))
    if hub_id:
        from huggingface_hub import try_to_load_from_cache

        for filename in ("model.safetensors", "pytorch_model.bin"):
            if isinstance(try_to_load_from_cache(hub_id, filename), str):
                return
        if os.environ.get("HF_HUB_OFFLINE", "").lower() in ("1", "true", "yes", "on"):
            raise WeightsLoadError(
                _no_weights_message(name, "not in the local cache and HF_HUB_OFFLINE is set")
            )
        host = urlparse(os.environ.get("HF_ENDPOINT", "https://huggingface.co")).hostname or "huggingface.co"
    else:
        if (Path(torch.hub.get_dir()) / "checkpoints" / Path(urlparse(url).path).name).is_file():
            return
        host = urlparse(url).hostname or url
    try:
        socket.create_connection((host, 443), timeout=timeout).close()
    except OSError as exc:
        raise WeightsLoadError(_no_weights_message(name, f"offline: {host} is unreachable ({exc})")) from None


def check_weights_source(config: TimmImageEncoderConfig) -> None:
    """Before anything is built: the weights file exists, or timm can get the pretrained weights (see
    :func:`check_pretrained_available`). Nothing to check when the encoder starts from scratch, or inside
    :func:`pretrained_weights_disabled` (a checkpoint supplies every weight)."""
    if not _load_pretrained:
        return
    if config.weights_path:
        path = Path(config.weights_path).expanduser()
        if not path.is_file():
            raise WeightsLoadError(f"model.image_encoder.weights_path={str(path)!r}: no such file")
        return
    if config.pretrained and _load_pretrained:
        with torch.device("meta"):
            backbone = create_backbone(config)
        check_pretrained_available(backbone, config.backbone)


def backbone_min_image_size(backbone: str) -> int:
    """The smallest image side ``backbone`` is meant for: its total stride (the last feature map's reduction),
    below which the final feature map has less than one pixel. Built on the meta device: no memory, no weights."""
    with torch.device("meta"):
        model = timm.create_model(backbone, pretrained=False)
    info = getattr(model, "feature_info", None)
    if info:
        return int(info[-1].get("reduction", 1))
    return 1


def check_image_size(config: TimmImageEncoderConfig, image_size: Sequence[int]) -> int:
    """Raise ValueError unless the backbone takes ``[H, W]`` images; returns the encoder's output size.

    The check runs the backbone on the meta device (shapes only): it needs no weights and costs milliseconds.
    """
    height, width = (int(v) for v in image_size)
    try:
        minimum = backbone_min_image_size(config.backbone)
    except RuntimeError as exc:
        raise ValueError(f"model.image_encoder.backbone={config.backbone!r}: {exc}") from None
    if height < minimum or width < minimum:
        raise ValueError(
            f"data.dataset.image_size=[{height}, {width}]: backbone {config.backbone!r} (model.image_encoder) "
            f"needs at least {minimum}x{minimum} pixels (its total stride)"
        )
    with torch.device("meta"):
        model = timm.create_model(config.backbone, pretrained=False, num_classes=config.num_features).eval()
        try:
            out = model(torch.empty(2, 3, height, width))
        except Exception as exc:  # noqa: BLE001 - a backbone with a fixed input size, for instance
            raise ValueError(
                f"data.dataset.image_size=[{height}, {width}]: backbone {config.backbone!r} (model.image_encoder) "
                f"does not take this size: {exc}"
            ) from None
    return int(out.shape[-1])


@register_encoder("timm", config=TimmImageEncoderConfig)
class TimmImageEncoder(ImageEncoder):
    """A timm backbone by name; with ``num_features=1000`` and ResNet-34 this is exactly TCP's image encoder."""

    def __init__(self, config: TimmImageEncoderConfig) -> None:
        super().__init__()
        self.config = config
        weights_path = config.weights_path if _load_pretrained else None
        download = config.pretrained and not weights_path and _load_pretrained
        self.backbone = create_backbone(config)
        if download:
            check_pretrained_available(self.backbone, config.backbone)
            try:
                self.backbone = create_backbone(config, pretrained=True)
            except Exception as exc:  # noqa: BLE001 - one line for the user instead of a hub traceback
                raise WeightsLoadError(
                    _no_weights_message(config.backbone, f"{type(exc).__name__}: {exc}")
                ) from exc
        if weights_path:
            self.load_weights(weights_path, config.strip_prefix)
        self.out_dim = self.backbone.num_classes or self.backbone.num_features
        scale = 1.0 if config.normalize_order == "tcp" else 255.0
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1) * scale, persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1) * scale, persistent=False)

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
        shapes = [
            f"{k} {tuple(v.shape)} vs {tuple(own[k].shape)}"
            for k, v in state.items()
            if k in own and own[k].shape != v.shape
        ]
        if shapes:
            raise WeightsLoadError(
                f"weights {str(path)!r} do not fit timm backbone {self.config.backbone!r}: "
                f"{len(shapes)} tensor(s) of other shapes, e.g. {shapes[:3]}"
            )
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
            if self.config.normalize_order == "tcp":
                x = x / 255.0  # torchvision's ToTensor (a true division), then Normalize: sub, div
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

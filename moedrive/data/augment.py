"""Training-time image augmentation as Bench2DriveZoo's TCP loader does it, in torchvision.transforms.v2.

Bench2DriveZoo's TCP (``TCP/data.py`` with ``img_aug = True`` in its config, ops in ``TCP/augment.py``, after
COiLTRAiNE) augments every training image with eight photometric ops, each applied with probability
``frequency``, in random order; nothing geometric, so the waypoint labels stay valid. Their strengths grow
with ``iteration = images_read / 32``, where ``images_read`` counts the images this process has read:

==========================  ===================================================================
frequency (each op)         ``min(0.05 + iteration / 200000, 1)``
per-channel probability     ``min(iteration / 1e6, 1)`` (an op draws one value per channel)
dropout                     ``0.198667 + (0.03856658 - 0.198667) / (1 + (iteration / 196416.6) ** 1.863486)``
Gaussian blur sigma         ``U(0, min(0.5 + 0.5 iteration / 100000, 1))``
additive Gaussian noise     std ``U(0, dropout)`` (0-255 scale)
coarse dropout              fraction ``U(0, dropout)`` of cells of ``U(0.08, 0.2)`` of the image size
pixel dropout               fraction ``U(0, dropout)``
add                         ``U(-a, a)``, ``a = 10 + 10 iteration / 100000``
multiply                    ``U(1 - 0.91 iteration / 500000, 1 + 2.5 iteration / 200000)``
linear contrast             ``U(1 - 0.5 iteration / 500000, 1 + 0.5 iteration / 500000)`` around 127.5
grayscale                   blend with the grey image by ``U(0, 1)``
==========================  ===================================================================

TCP's loader workers are not persistent, so its count restarts every epoch and the strengths stay close to
their starting values (frequency 0.05, dropout 0.039, blur sigma up to 0.5, add up to 10). moedrive's
loader workers are persistent, so the count keeps growing over a run, as it would in one long TCP epoch.
Random numbers come from torch's generator (seeded per loader worker by the ``DataLoader``), so a seeded
run augments identically. Images stay ``uint8 [3, H, W]``; validation and test data are never augmented.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torchvision.transforms import v2
from torchvision.transforms.v2 import functional as F  # noqa: N812 - torchvision's own alias

__all__ = ["TcpAugment", "TcpAugmentParams", "tcp_augment_params"]


@dataclass(frozen=True)
class TcpAugmentParams:
    """The strengths of TCP's augmentation after some number of images (see the module docstring)."""

    frequency: float
    per_channel: float
    dropout: float
    blur: float
    add: float
    multiply: tuple[float, float]
    contrast: tuple[float, float]


def tcp_augment_params(images_read: int) -> TcpAugmentParams:
    """TCP's schedule (``TCP/augment.py``'s ``hard``) after ``images_read`` images."""
    it = images_read / 32
    return TcpAugmentParams(
        frequency=min(0.05 + it / 200000.0, 1.0),
        per_channel=min(it / 1000000.0, 1.0),
        dropout=0.198667 + (0.03856658 - 0.198667) / (1 + (it / 196416.6) ** 1.863486),
        blur=min(0.5 + 0.5 * it / 100000.0, 1.0),
        add=10 + 10 * it / 100000.0,
        multiply=(1 - 0.91 * it / 500000.0, 1 + 2.5 * it / 200000.0),
        contrast=(1 - 0.5 * it / 500000.0, 1 + 0.5 * it / 500000.0),
    )


def _uniform(low: float, high: float, n: int = 1) -> torch.Tensor:
    return low + (high - low) * torch.rand(n)


def _to_uint8(image: torch.Tensor) -> torch.Tensor:
    return image.round_().clamp_(0, 255).to(torch.uint8)


class _Photometric(v2.Transform):
    """One op on a ``uint8 [C, H, W]`` image; with probability ``per_channel`` it draws one value per
    channel."""

    def __init__(self, per_channel: float) -> None:
        super().__init__()
        self.per_channel = per_channel

    def _channels(self, image: torch.Tensor) -> int:
        return image.shape[-3] if float(torch.rand(())) < self.per_channel else 1

    def make_params(self, flat_inputs: list[Any]) -> dict[str, Any]:  # drawn in transform, per image
        return {}

    def transform(self, inpt: Any, params: dict[str, Any]) -> Any:
        if not isinstance(inpt, torch.Tensor) or inpt.dtype != torch.uint8:
            return inpt
        return _to_uint8(self.apply(inpt.float()))

    def apply(self, image: torch.Tensor) -> torch.Tensor:  # float [C, H, W] in 0..255
        raise NotImplementedError


class _Blur(_Photometric):
    def __init__(self, max_sigma: float) -> None:
        super().__init__(0.0)
        self.max_sigma = max_sigma

    def apply(self, image: torch.Tensor) -> torch.Tensor:
        sigma = float(_uniform(0.0, self.max_sigma))
        if sigma < 0.05:  # below what a 3-tap kernel can show
            return image
        radius = math.ceil(3 * sigma)
        taps = torch.exp(-0.5 * (torch.arange(-radius, radius + 1, dtype=torch.float32) / sigma) ** 2)
        taps = taps / taps.sum()
        # separable, as sums of shifted copies: torch's depthwise conv2d (what F.gaussian_blur runs) takes
        # ~60 ms for a 256x900 image on one CPU core, this ~20 ms; the same result to 1e-4 (reflect padding)
        h, w = image.shape[-2:]
        padded = torch.nn.functional.pad(image[None], (radius, radius, radius, radius), mode="reflect")[0]
        rows = sum(float(t) * padded[:, :, k : k + w] for k, t in enumerate(taps))
        return sum(float(t) * rows[:, k : k + h, :] for k, t in enumerate(taps))


class _Noise(_Photometric):
    def __init__(self, max_std: float, per_channel: float) -> None:
        super().__init__(per_channel)
        self.max_std = max_std

    def apply(self, image: torch.Tensor) -> torch.Tensor:
        std = float(_uniform(0.0, self.max_std))
        c, h, w = image.shape
        return image + std * torch.randn(self._channels(image), h, w)


class _CoarseDropout(_Photometric):
    def __init__(self, max_fraction: float, per_channel: float) -> None:
        super().__init__(per_channel)
        self.max_fraction = max_fraction

    def apply(self, image: torch.Tensor) -> torch.Tensor:
        fraction, size = float(_uniform(0.0, self.max_fraction)), float(_uniform(0.08, 0.2))
        c, h, w = image.shape
        cells = torch.rand(1, self._channels(image), max(1, round(h * size)), max(1, round(w * size)))
        keep = torch.nn.functional.interpolate((cells >= fraction).float(), size=(h, w), mode="nearest")
        return image * keep[0]


class _Dropout(_Photometric):
    def __init__(self, max_fraction: float, per_channel: float) -> None:
        super().__init__(per_channel)
        self.max_fraction = max_fraction

    def apply(self, image: torch.Tensor) -> torch.Tensor:
        fraction = float(_uniform(0.0, self.max_fraction))
        c, h, w = image.shape
        return image * (torch.rand(self._channels(image), h, w) >= fraction)


class _Add(_Photometric):
    def __init__(self, amount: float, per_channel: float) -> None:
        super().__init__(per_channel)
        self.amount = amount

    def apply(self, image: torch.Tensor) -> torch.Tensor:
        return image + _uniform(-self.amount, self.amount, self._channels(image)).view(-1, 1, 1)


class _Multiply(_Photometric):
    def __init__(self, low: float, high: float, per_channel: float) -> None:
        super().__init__(per_channel)
        self.low, self.high = low, high

    def apply(self, image: torch.Tensor) -> torch.Tensor:
        return image * _uniform(self.low, self.high, self._channels(image)).view(-1, 1, 1)


class _LinearContrast(_Multiply):
    def apply(self, image: torch.Tensor) -> torch.Tensor:
        alpha = _uniform(self.low, self.high, self._channels(image)).view(-1, 1, 1)
        return 127.5 + alpha * (image - 127.5)


class _Grayscale(_Photometric):
    def __init__(self) -> None:
        super().__init__(0.0)

    def apply(self, image: torch.Tensor) -> torch.Tensor:
        alpha = float(torch.rand(()))
        grey = F.rgb_to_grayscale(image, num_output_channels=1)
        return (1 - alpha) * image + alpha * grey


def tcp_pipeline(params: TcpAugmentParams) -> v2.Transform:
    """The eight ops, each with probability ``params.frequency``, in random order (``uint8 [3, H, W]``)."""
    pc = params.per_channel
    ops = [
        _Blur(params.blur),
        _Noise(params.dropout, pc),
        _CoarseDropout(params.dropout, pc),
        _Dropout(params.dropout, pc),
        _Add(params.add, pc),
        _Multiply(*params.multiply, pc),
        _LinearContrast(*params.contrast, pc),
        _Grayscale(),
    ]
    return v2.RandomOrder([v2.RandomApply([op], p=params.frequency) for op in ops])


class TcpAugment:
    """Callable augmenter holding TCP's image count (``images_read``); one per dataset (so per worker)."""

    def __init__(self, images_read: int = 0) -> None:
        self.images_read = images_read
        self._params: TcpAugmentParams | None = None
        self._pipeline: v2.Transform | None = None

    def __call__(self, image: torch.Tensor) -> torch.Tensor:
        """Augment one ``uint8 [3, H, W]`` image (a new tensor; the input is not modified)."""
        if image.dtype != torch.uint8 or image.ndim != 3 or image.shape[0] != 3:
            raise ValueError(
                f"augmentation expects a uint8 [3, H, W] image, got {image.dtype} {list(image.shape)}"
            )
        params = tcp_augment_params(self.images_read)
        if params != self._params:  # the strengths change slowly: rebuild only when they do
            self._params, self._pipeline = params, tcp_pipeline(params)
        self.images_read += 1
        return self._pipeline(image.clone())

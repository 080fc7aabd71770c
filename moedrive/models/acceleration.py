"""Runtime options for a DrivingPolicy: channels-last memory, bf16 autocast and ``torch.compile``.

All three act on the policy's **image encoder**, which is where the time goes (ResNet-34 on 256x900 is >95 % of a
GEMINUS forward); the join, router and expert bank stay eager fp32, because their cost is small and routing
compares an entropy against a threshold, which bf16 rounding could flip. None of them changes the module tree, so
state-dict keys (checkpoints) are unaffected:

- ``channels_last``: the encoder's 4-d weights are stored NHWC and the image is converted to NHWC on entry (oneDNN's
  preferred convolution layout on CPU, and cuDNN's with tensor cores);
- ``bf16``: the encoder runs under ``torch.autocast(dtype=torch.bfloat16)`` and returns a float32 feature;
- ``compile``: ``nn.Module.compile`` on the encoder (needs a C++ compiler on CPU: checked up front, with a clear
  error instead of a failure deep inside inductor at the first forward).

Each option is tested to give the eager fp32 outputs within tolerance (tests/models/test_dispatch.py).
"""

from __future__ import annotations

import shutil
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any

import torch
from torch import Tensor, nn


class AccelerationError(RuntimeError):
    """A runtime option cannot be applied here (e.g. ``compile`` without a C++ compiler)."""


@dataclass(frozen=True)
class RuntimeOptions:
    channels_last: bool = False
    bf16: bool = False
    compile: bool = False
    compile_mode: str | None = None
    """``torch.compile`` mode (``None``: default; ``"max-autotune"`` ...)."""

    @classmethod
    def from_dict(cls, values: Mapping[str, Any] | RuntimeOptions | None) -> RuntimeOptions:
        """From a config node (``runtime: {bf16: true}``); unknown keys are refused with the known ones."""
        if values is None:
            return cls()
        if isinstance(values, RuntimeOptions):
            return values
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown runtime option(s) {unknown}; known: {sorted(known)}")
        return cls(**dict(values))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @property
    def any(self) -> bool:
        return self.channels_last or self.bf16 or self.compile


class _Bf16Forward:
    """``forward`` replacement: the original under bf16 autocast, the result cast back to float32."""

    def __init__(self, forward: Any) -> None:
        self.forward = forward

    def __call__(self, image: Tensor, *args: Any, **kwargs: Any) -> Tensor:
        with torch.autocast(device_type=image.device.type, dtype=torch.bfloat16):
            out = self.forward(image, *args, **kwargs)
        return out.float()


def _to_channels_last(module: nn.Module, args: tuple[Any, ...]) -> tuple[Any, ...]:
    image = args[0]
    if isinstance(image, Tensor) and image.dim() == 4:
        return (image.contiguous(memory_format=torch.channels_last), *args[1:])
    return args


def compile_available() -> tuple[bool, str]:
    """Whether ``torch.compile`` can generate code here, and why not (CPU inductor needs a C++ compiler)."""
    if not hasattr(torch, "compile"):
        return False, f"torch {torch.__version__} has no torch.compile"
    for compiler in ("c++", "g++", "clang++", "cc"):
        if shutil.which(compiler):
            return True, ""
    return False, "torch.compile on CPU needs a C++ compiler (c++/g++/clang++) on PATH; none was found"


def apply_runtime(policy: nn.Module, options: RuntimeOptions | Mapping[str, Any] | None) -> nn.Module:
    """Apply ``options`` to ``policy`` (a :class:`~moedrive.models.policy.DrivingPolicy`) in place; returns it.

    Works for inference and for training (autocast covers the backward of what ran under it). Apply once, after
    moving the policy to its device.
    """
    options = RuntimeOptions.from_dict(options)
    if not options.any:
        return policy
    encoder = getattr(policy, "image_encoder", None)
    if not isinstance(encoder, nn.Module):
        raise AccelerationError(f"{type(policy).__name__} has no image_encoder module to accelerate")
    if getattr(encoder, "_moedrive_runtime", None) is not None:
        raise AccelerationError(f"runtime options were already applied: {encoder._moedrive_runtime}")
    if options.compile:
        ok, why = compile_available()
        if not ok:
            raise AccelerationError(f"runtime.compile=true is not possible here: {why}")
    if options.channels_last:
        encoder.to(memory_format=torch.channels_last)
        encoder.register_forward_pre_hook(_to_channels_last)
    if options.bf16:
        encoder.forward = _Bf16Forward(encoder.forward)  # type: ignore[method-assign]
    if options.compile:
        encoder.compile(mode=options.compile_mode, dynamic=False)
    encoder._moedrive_runtime = options
    return policy

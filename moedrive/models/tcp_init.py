"""Start a mixture of experts from TCP: every expert and the shared encoders from one SingleExpert checkpoint.

``model.init_from=tcp_single_expert.ckpt`` (a checkpoint of ``moedrive convert tcp``, or any moedrive
SingleExpert checkpoint with the same encoders) initialises, when the policy is built for training:

- the image encoder, the measurement encoder and the speed head: copied;
- every expert of a ``gru`` bank (its join MLP, GRU decoder, waypoint output, value and feature heads): the one
  expert's tensors, copied into each expert's slice, so at step 0 every expert *is* TCP's trajectory branch;
  with ``model/join=shared`` the expert's join goes to the policy's shared join instead;
- a ``lora`` bank: the shared planner from the expert, the adapters as built (``B = 0``: every expert equal);
- the router: fresh, as built.

Anything that does not fit stops the build in one line naming the tensor (:class:`InitFromError`). Nothing is
read when the policy is rebuilt to load a checkpoint (inside
:func:`~moedrive.models.encoders.pretrained_weights_disabled`): its own weights replace these.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from moedrive.checkpoints import CheckpointError, load_checkpoint, policy_state_dict
from moedrive.errors import UserError

COPIED = ("image_encoder.", "measurement_encoder.", "speed_head.")
"""Policy parts copied as they are from the SingleExpert checkpoint."""
FRESH = ("router.",)
"""Policy parts left as built."""
FRESH_SUFFIXES = (".lora_a", ".lora_b")
"""Bank tensors left as built (LoRA adapters: ``B`` starts at zero)."""


class InitFromError(UserError):
    """``model.init_from`` cannot initialise this model; one line naming the file and the tensor."""


@dataclass
class InitReport:
    """What :func:`init_from_single_expert` did."""

    copied: list[str] = field(default_factory=list)
    """Target tensors set from the checkpoint."""
    fresh: list[str] = field(default_factory=list)
    """Target tensors left as built (the router, LoRA adapters)."""


def _source_state(path: str | Path) -> dict[str, Tensor]:
    try:
        checkpoint = load_checkpoint(path)
    except FileNotFoundError:
        raise InitFromError(f"model.init_from={str(path)!r}: no such file") from None
    except CheckpointError as exc:
        raise InitFromError(
            f"model.init_from: {exc} (a Bench2DriveZoo TCP checkpoint is converted first: moedrive convert tcp)"
        ) from None
    experts = checkpoint["hyper_parameters"]["model"].get("experts", {})
    state = policy_state_dict(checkpoint, path)
    stacked = [v for k, v in state.items() if k.startswith("experts.")]
    if experts.get("name") != "gru" or not stacked or any(v.shape[0] != 1 for v in stacked):
        raise InitFromError(
            f"model.init_from={str(path)!r}: not a SingleExpert checkpoint (one 'gru' expert); got experts "
            f"{experts.get('name')!r} with {stacked[0].shape[0] if stacked else 0} expert(s)"
        )
    return state


def _targets(name: str, source: dict[str, Tensor]) -> str | None:
    """The source (SingleExpert) tensor a target tensor is initialised from, or None to leave it as built."""
    if name.startswith(FRESH) or name.endswith(FRESH_SUFFIXES):
        return None
    if name.startswith(COPIED) or name.startswith("experts.") or name in source:
        return name
    if name.startswith(
        "join.0."
    ):  # the shared join (Sequential(mlp, ReLU)): mlp layers 0, 2, 4 -> join 0, 1, 2
        layer, _, param = name[len("join.0.") :].partition(".")
        if layer.isdigit() and int(layer) % 2 == 0:
            return f"experts.join.{int(layer) // 2}.{param}"
    return name  # unknown: reported as not initialised


def init_from_single_expert(policy: nn.Module, path: str | Path) -> InitReport:
    """Initialise ``policy`` (a :class:`~moedrive.models.policy.DrivingPolicy`) from the SingleExpert checkpoint
    ``path`` as the module doc says; returns which tensors were copied and which left fresh.

    Raises:
        InitFromError: not a SingleExpert checkpoint, a tensor of another shape, a model tensor with no source,
            or a source tensor with no place in the model (one line, naming it).
    """
    source = _source_state(path)
    used: set[str] = set()
    report = InitReport()
    own = policy.state_dict()
    updates: dict[str, Tensor] = {}
    for name, target in own.items():
        key = _targets(name, source)
        if key is None:
            report.fresh.append(name)
            continue
        if key not in source:
            raise InitFromError(
                f"model.init_from={str(path)!r}: model tensor {name!r} {list(target.shape)} has no counterpart "
                f"{key!r} in the SingleExpert checkpoint"
            )
        value = source[key]
        if key.startswith("experts.") and not name.startswith("experts."):
            value = value[0]  # the expert's join -> the policy's shared join
        elif key.startswith("experts."):
            if target.dim() == value.dim():  # stacked [E, ...]: every expert gets the one expert's tensor
                value = value.expand_as(target) if target.shape[1:] == value.shape[1:] else value
            else:  # a shared (LoRA base) layer
                value = value[0]
        if value.shape != target.shape:
            raise InitFromError(
                f"model.init_from={str(path)!r}: tensor {key!r} {list(source[key].shape)} does not fit model "
                f"tensor {name!r} {list(target.shape)}"
            )
        updates[name] = value.to(target.dtype)
        used.add(key)
        report.copied.append(name)
    unused = sorted(set(source) - used)
    if unused:
        raise InitFromError(
            f"model.init_from={str(path)!r}: SingleExpert tensor {unused[0]!r} has no place in this model"
            + (f" (and {len(unused) - 1} more)" if len(unused) > 1 else "")
            + " (e.g. an expert's join into a model without one)"
        )
    with torch.no_grad():
        for name, value in updates.items():
            _assign(policy, name, value)
    return report


def _assign(policy: nn.Module, name: str, value: Tensor) -> None:
    module_name, _, attr = name.rpartition(".")
    module = policy.get_submodule(module_name) if module_name else policy
    current = getattr(module, attr)
    if isinstance(current, Tensor):
        current.copy_(value)
    else:  # pragma: no cover - every state-dict entry is a tensor
        raise TypeError(name)


def check_init_from(path: Any) -> None:
    """Before anything is built: the file exists (``validate_model_config``)."""
    if path is None:
        return
    if not isinstance(path, str | Path) or not str(path):
        raise ValueError(f"model.init_from={path!r}: must be a checkpoint path or null")
    if not Path(path).expanduser().is_file():
        raise InitFromError(f"model.init_from={str(path)!r}: no such file")

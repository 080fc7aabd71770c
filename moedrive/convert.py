"""``moedrive convert tcp``: Bench2DriveZoo's published TCP weights -> a moedrive SingleExpert checkpoint.

    moedrive convert tcp tcp_b2d.ckpt --out tcp_single_expert.ckpt

Bench2DriveZoo's TCP (branch ``tcp/admlp``, ``TCP/model.py``) is TCP's trajectory branch plus a control branch.
moedrive's SingleExpert in the paper layout (``experiment=single_expert``: ResNet-34 on 256x900, the measurement
encoder, one GRU expert with its own join, the speed head) *is* the trajectory branch, tensor for tensor:

==========================================  ==================================================================
Zoo (after the Lightning ``model.`` prefix)   moedrive policy
==========================================  ==================================================================
``perception.*`` (torchvision ResNet-34)      ``image_encoder.backbone.*`` (timm ResNet-34: the same names)
``measurements.{0,2}``                        ``measurement_encoder.net.{0,2}``
``join_traj.{0,2,4}``                         ``experts.join.{0,1,2}``           (a leading expert axis of 1)
``decoder_traj.{weight,bias}_{ih,hh}``        ``experts.gru_{ih,hh}.{weight,bias}``
``output_traj``                               ``experts.output``
``value_branch_traj.{0,2,5}``                 ``experts.value_{1,2,3}``
``feature_branch_traj.0``                     ``experts.feature_out``
``speed_branch.{0,2,5}``                      ``speed_head.{0,2,5}``
==========================================  ==================================================================

The control branch (``join_ctrl``, ``value_branch_ctrl``, ``feature_branch_ctrl``, ``policy_head``,
``decoder_ctrl``, ``output_ctrl``, ``action_head``, ``init_att``, ``wp_att``, ``merge``) has no counterpart in the
paper's model: its tensors are dropped and listed by name. The mapping is strict, unlike the Zoo agent's
``load_state_dict(strict=False)``: a trajectory tensor that is missing or has another shape, or any key that is
neither trajectory nor control branch, stops the conversion with one line naming it (exit status 2), and nothing
is written.

The result is an ordinary moedrive checkpoint (``state_dict`` with ``policy.`` prefixes, ``hyper_parameters``,
``datamodule_hyper_parameters`` and the run config under ``moedrive``, as ``moedrive fit`` writes them), with
``data.dataset.camera: tcp_three`` and ``image_size: [256, 900]`` (the Zoo's input: left, front and right cameras
stitched) and the image encoder's ``normalize_order: tcp`` (TCP's ``x / 255`` then ``(x - mean) / std``), so that
``moedrive test``, ``drive``, ``export`` and the CARLA agent load it as any other; ``conversion`` in the file
records the source, its sha256 and the dropped tensors.
"""

from __future__ import annotations

import argparse
import copy
import functools
import hashlib
import re
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from moedrive.errors import UserError

ZOO_PREFIX = "model."
"""Bench2DriveZoo's ``TCP_planner`` (a LightningModule) keeps the network as ``self.model``."""

CONTROL_BRANCH = (
    "join_ctrl",
    "value_branch_ctrl",
    "feature_branch_ctrl",
    "policy_head",
    "decoder_ctrl",
    "output_ctrl",
    "action_head",
    "init_att",
    "wp_att",
    "merge",
)
"""The Zoo TCP's control-branch modules: dropped (the paper's model has no control branch)."""

TCP_IMAGE_SIZE = (256, 900)
"""The Zoo's input: the stitched left-front-right panorama resized to 256x900."""

_LAYER_MAPS: tuple[tuple[str, str, dict[str, str]], ...] = (
    # (Zoo module, moedrive module, {Zoo sub-layer: moedrive sub-layer})
    ("measurements", "measurement_encoder.net", {"0": "0", "2": "2"}),
    ("join_traj", "experts.join", {"0": "0", "2": "1", "4": "2"}),
    ("output_traj", "experts.output", {"": ""}),
    ("value_branch_traj", "experts", {"0": "value_1", "2": "value_2", "5": "value_3"}),
    ("feature_branch_traj", "experts", {"0": "feature_out"}),
    ("speed_branch", "speed_head", {"0": "0", "2": "2", "5": "5"}),
)
_GRU = {
    "weight_ih": "gru_ih.weight",
    "bias_ih": "gru_ih.bias",
    "weight_hh": "gru_hh.weight",
    "bias_hh": "gru_hh.bias",
}


class ConversionError(UserError):
    """A Zoo checkpoint that does not convert; the message is one line naming the file and the tensor."""


def moedrive_name(zoo_name: str) -> str | None:
    """The moedrive policy tensor a Zoo TCP trajectory-branch tensor maps to (no ``model.`` prefix), or None
    when ``zoo_name`` is not a trajectory-branch tensor."""
    if zoo_name.startswith("perception."):
        return "image_encoder.backbone." + zoo_name[len("perception.") :]
    module, _, rest = zoo_name.partition(".")
    if module == "decoder_traj":
        return f"experts.{_GRU[rest]}" if rest in _GRU else None
    for zoo_module, target, layers in _LAYER_MAPS:
        if module != zoo_module:
            continue
        layer, _, param = rest.rpartition(".")
        if param not in ("weight", "bias") or layer not in layers:
            return None
        sub = layers[layer]
        return ".".join(part for part in (target, sub, param) if part)
    return None


def is_control_branch(zoo_name: str) -> bool:
    return zoo_name.split(".", 1)[0] in CONTROL_BRANCH


def zoo_state_dict(checkpoint: Mapping[str, Any], path: str | Path = "checkpoint") -> dict[str, Any]:
    """The TCP network's tensors of a Zoo checkpoint: a Lightning checkpoint's ``state_dict`` with ``model.``
    prefixes, or a bare state dict (with or without the prefixes)."""
    state = checkpoint.get("state_dict", checkpoint)
    if not isinstance(state, Mapping) or not state:
        raise ConversionError(f"{path}: no state dict (expected a Lightning checkpoint or a bare state dict)")
    import torch

    bad = [k for k, v in state.items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise ConversionError(
            f"{path}: state dict entry {bad[0]!r} is a {type(state[bad[0]]).__name__}, not a tensor"
        )
    prefixed = [k for k in state if k.startswith(ZOO_PREFIX)]
    if prefixed and len(prefixed) != len(state):
        other = next(k for k in state if not k.startswith(ZOO_PREFIX))
        raise ConversionError(
            f"{path}: key {other!r} lacks the {ZOO_PREFIX!r} prefix the other {len(prefixed)} keys have"
        )
    cut = len(ZOO_PREFIX) if prefixed else 0
    return {k[cut:]: v for k, v in state.items()}


@dataclass
class Conversion:
    """The result of :func:`convert_state_dict`."""

    policy_state: dict[str, Any]
    """The moedrive policy's state dict (no ``policy.`` prefix)."""
    dropped: list[str] = field(default_factory=list)
    """The Zoo's control-branch tensors left out, by name."""


def _shape(value: Any) -> list[int]:
    return [int(v) for v in value.shape]


def convert_state_dict(
    zoo: Mapping[str, Any], target: Mapping[str, Any], path: str | Path = "checkpoint"
) -> Conversion:
    """Map a Zoo TCP state dict (no ``model.`` prefix) onto ``target``, a SingleExpert policy's state dict
    (its names and shapes; values are not read).

    Raises:
        ConversionError: a key that is neither trajectory nor control branch, a trajectory tensor of another
            shape than the paper model's, or a trajectory tensor missing; one line, naming the tensor.
    """
    out: dict[str, Any] = {}
    dropped: list[str] = []
    for name, value in zoo.items():
        if is_control_branch(name):
            dropped.append(name)
            continue
        mapped = moedrive_name(name)
        if mapped is None or mapped not in target:
            raise ConversionError(
                f"{path}: tensor {name!r} {_shape(value)} is neither in TCP's trajectory branch nor in its "
                f"control branch ({', '.join(CONTROL_BRANCH)}); not a Bench2DriveZoo TCP checkpoint?"
            )
        want = _shape(target[mapped])
        expert_axis = mapped.startswith("experts.")
        if (want[1:] if expert_axis else want) != _shape(value) or (expert_axis and want[0] != 1):
            need = want[1:] if expert_axis else want
            raise ConversionError(
                f"{path}: tensor {name!r} has shape {_shape(value)}, TCP's trajectory branch (ResNet-34 on "
                f"256x900, moedrive {mapped!r}) needs {need}"
            )
        out[mapped] = value.unsqueeze(0) if expert_axis else value
    missing = [k for k in target if k not in out]
    if missing:
        zoo_names = {moedrive_name_inverse(k) or k for k in missing}
        first = sorted(zoo_names)[0]
        raise ConversionError(
            f"{path}: trajectory-branch tensor {first!r} is missing"
            + (f" (and {len(missing) - 1} more)" if len(missing) > 1 else "")
            + "; nothing written"
        )
    return Conversion({k: out[k] for k in target}, sorted(dropped))


def moedrive_name_inverse(name: str) -> str | None:
    """The Zoo name of a moedrive SingleExpert tensor (the inverse of :func:`moedrive_name`), or None."""
    if name.startswith("image_encoder.backbone."):
        return "perception." + name[len("image_encoder.backbone.") :]
    for gru, target in _GRU.items():
        if name == f"experts.{target}":
            return f"decoder_traj.{gru}"
    layer, _, param = name.rpartition(".")
    for zoo_module, target, layers in _LAYER_MAPS:
        for zoo_layer, sub in layers.items():
            if ".".join(p for p in (target, sub) if p) == layer:
                return ".".join(p for p in (zoo_module, zoo_layer, param) if p)
    return None


# --- the checkpoint around the weights ---------------------------------------------------------------------------

TCP_OVERRIDES = (
    "experiment=single_expert",
    "data=bench2drive",
    "data.dataset.camera=tcp_three",
    f"data.dataset.image_size=[{TCP_IMAGE_SIZE[0]},{TCP_IMAGE_SIZE[1]}]",
    "data.dataset.root='???'",
    "model.image_encoder.pretrained=false",
    "model.image_encoder.normalize_order=tcp",
)
"""The run config of a converted checkpoint: ``moedrive fit`` with these overrides builds the same model."""


def tcp_run_config() -> tuple[dict[str, Any], dict[str, Any]]:
    """``(config sections, group choices)`` of :data:`TCP_OVERRIDES`, composed as ``moedrive fit`` would (once
    per process: Hydra takes seconds; each call returns its own copy)."""
    return copy.deepcopy(_composed_run_config())


@functools.lru_cache(maxsize=1)
def _composed_run_config() -> tuple[dict[str, Any], dict[str, Any]]:
    from omegaconf import OmegaConf

    from moedrive.cli.run_config import CHECKPOINT_SECTIONS
    from moedrive.cli.summary import compose_config

    cfg = compose_config(list(TCP_OVERRIDES))
    choices = OmegaConf.to_container(cfg.hydra.runtime.choices, resolve=True)
    sections: dict[str, Any] = {}
    for key in CHECKPOINT_SECTIONS:
        if key == "experiment_name":
            sections[key] = str(choices["experiment"])  # ${hydra:...} resolves only inside a Hydra run
        elif key in cfg:
            node = cfg[key]
            sections[key] = OmegaConf.to_container(node, resolve=True) if OmegaConf.is_config(node) else node
    return sections, {str(k): (None if v is None else str(v)) for k, v in choices.items()}


def target_state_shapes(model_cfg: Mapping[str, Any]) -> dict[str, Any]:
    """The state dict (on the meta device: names, shapes, no memory) of the policy ``model_cfg`` builds."""
    import torch

    from moedrive.models.policy import build_policy

    with torch.device("meta"):
        return build_policy(dict(model_cfg), pretrained=False).state_dict()


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def convert_tcp_checkpoint(src: str | Path, dst: str | Path) -> Conversion:
    """Convert a Bench2DriveZoo TCP checkpoint ``src`` into a moedrive SingleExpert checkpoint ``dst``
    (see the module doc). The file is written only when every trajectory tensor mapped, and is read back
    through :func:`moedrive.inference.load_policy` before this returns."""
    import torch

    from moedrive.checkpoints import POLICY_PREFIX, read_checkpoint
    from moedrive.cli.run_config import CHECKPOINT_KEY
    from moedrive.inference import load_policy

    src, dst = Path(src), Path(dst)
    zoo = zoo_state_dict(read_checkpoint(src), src)
    sections, choices = tcp_run_config()
    model_cfg = sections["model"]
    conversion = convert_state_dict(zoo, target_state_shapes(model_cfg), src)
    dataset = sections["data"]["dataset"]
    checkpoint = {
        "state_dict": {
            POLICY_PREFIX + k: v.detach().clone().contiguous() for k, v in conversion.policy_state.items()
        },
        "hyper_parameters": {
            "model": model_cfg,
            "loss": sections.get("loss", {}),
            "optimizer": sections.get("optimizer", {}),
            "runtime": sections.get("runtime", {}),
        },
        "datamodule_hyper_parameters": {
            "dataset": dataset,
            "batch_size": sections["data"].get("batch_size", 96),
            "eval_batch_size": sections["data"].get("eval_batch_size", 96),
        },
        CHECKPOINT_KEY: {"config": sections, "choices": choices},
        "epoch": 0,
        "global_step": 0,
        "pytorch-lightning_version": _lightning_version(),
        "conversion": {
            "from": "Bench2DriveZoo TCP (tcp/admlp, TCP/model.py): trajectory branch",
            "source": str(src),
            "source_sha256": _sha256(src),
            "dropped": list(conversion.dropped),
        },
    }
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(f".{dst.name}.tmp")
    torch.save(checkpoint, tmp)
    tmp.replace(dst)
    policy, _ = load_policy(dst)  # read back: the weights fit the model its config builds
    del policy
    return conversion


def _lightning_version() -> str:
    import importlib.metadata

    try:
        return importlib.metadata.version("lightning")
    except importlib.metadata.PackageNotFoundError:  # pragma: no cover
        return "0.0.0"


def main(argv: list[str] | None = None) -> int:
    """``moedrive convert tcp ZOO.ckpt --out OUT.ckpt``: Bench2DriveZoo TCP -> moedrive SingleExpert."""
    parser = argparse.ArgumentParser(prog="moedrive convert", description=main.__doc__)
    sub = parser.add_subparsers(dest="format", required=True)
    tcp = sub.add_parser("tcp", help="Bench2DriveZoo's TCP (tcp/admlp): the trajectory branch")
    tcp.add_argument(
        "checkpoint", help="the Zoo checkpoint (Lightning, model.-prefixed, or a bare state dict)"
    )
    tcp.add_argument("--out", required=True, help="the moedrive checkpoint to write")
    args = parser.parse_args(argv)
    try:
        conversion = convert_tcp_checkpoint(args.checkpoint, args.out)
    except FileNotFoundError as exc:
        raise ConversionError(str(exc)) from None
    print(
        f"dropped {len(conversion.dropped)} control-branch tensor(s) (no counterpart in the paper's model): "
        + " ".join(conversion.dropped),
        file=sys.stderr,
    )
    params = sum(
        int(v.numel())
        for k, v in conversion.policy_state.items()
        if not re.search(r"running_|num_batches", k)
    )
    print(
        f"wrote {args.out}: SingleExpert (camera tcp_three, 256x900), {len(conversion.policy_state)} tensors, "
        f"{params:,} parameters"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())

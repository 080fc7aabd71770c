"""``moedrive export``: a trained policy as a self-contained program for deployment (no moedrive, no Python class).

    moedrive export --ckpt RUN/checkpoints/last.ckpt --expert routed --out policy.pt2
    moedrive export --ckpt RUN/checkpoints/last.ckpt --expert global --out global.pt2

The exported function takes plain tensors and returns plain tensors::

    image         uint8   [B, 3, H, W]  RGB at the checkpoint's image_size, prepared as in training
    speed         float32 [B]           m/s
    target_point  float32 [B, 2]        ego frame (forward, right), m
    command       float32 [B, 6]        one-hot RoadOption (moedrive.inference.commands_one_hot)
    -> waypoints  float32 [B, K, 2],  expert_index int64 [B]

with a dynamic batch size. ``--expert NAME`` exports one expert's path (encoders, that expert; no router),
``--expert routed`` the whole routed policy. Routing is data-dependent (each sample picks its expert), which
``torch.export`` cannot trace as moedrive's eager bank runs it (grouping samples by expert); the exported routed
program therefore decodes with every expert and picks each sample's trajectory (and applies the router's gates),
which gives the eager outputs at the cost of E small GRU decoders instead of one (the image encoder dominates).

``torch.export`` (a ``.pt2`` ExportedProgram, loadable with ``torch.export.load`` in any Python with torch) is the
default; ``--method torchscript`` (or ``auto`` when ``torch.export`` fails) writes a traced TorchScript module
instead (``torch.jit.load``; also loadable from C++ libtorch). Each export is checked against the eager policy
on random inputs at batch 1 and 4 before it is written; a mismatch above ``--atol`` writes nothing and ends with
one line and exit status 2.
The file carries its metadata (expert names, image size, crop, chosen path) as ``metadata.json``:
:func:`load_exported` returns it with the callable.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from moedrive.errors import UserError
from moedrive.types import COMMAND, IMAGE, NUM_COMMANDS, SPEED, TARGET_POINT

ROUTED = "routed"
METHODS = ("export", "torchscript", "auto")
METADATA = "metadata.json"
FORMAT_VERSION = 1


class ExportError(UserError):
    """The policy cannot be exported as asked (one line naming what and why)."""


class PolicyPath(nn.Module):
    """The policy as a function of plain tensors: one expert's path, or the routed policy (see the module doc).

    Args:
        policy: a :class:`moedrive.models.policy.DrivingPolicy` (put in eval mode).
        expert: an expert's name, or ``"routed"``.
    """

    def __init__(self, policy: nn.Module, expert: str = ROUTED) -> None:
        super().__init__()
        names = list(policy.expert_names)
        if expert != ROUTED and expert not in names:
            raise ExportError(f"--expert {expert!r}: the policy's experts are {names} (or {ROUTED!r})")
        self.policy = policy.eval()
        self.expert = expert
        self.expert_index = None if expert == ROUTED else names.index(expert)

    def forward(
        self, image: Tensor, speed: Tensor, target_point: Tensor, command: Tensor
    ) -> tuple[Tensor, Tensor]:
        batch = {IMAGE: image, SPEED: speed, TARGET_POINT: target_point, COMMAND: command}
        feature, _ = self.policy.encode(batch)
        if self.expert_index is not None:
            waypoints = self.policy.experts(feature, target_point, self.expert_index).waypoints
            return waypoints, torch.full_like(speed, self.expert_index, dtype=torch.long)
        decision = self.policy.router(feature, None)
        every = self.policy.experts(feature, target_point, None).waypoints  # [E, B, K, 2]
        rows = torch.arange(every.shape[1], device=every.device)
        waypoints = torch.zeros_like(every[0])
        for index, gate in decision.slots():
            picked = every[index, rows]
            waypoints = waypoints + (picked if gate is None else picked * gate[:, None, None])
        return waypoints, decision.assignment


def example_inputs(
    batch_size: int, image_size: tuple[int, int], seed: int = 0, device: str | torch.device = "cpu"
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Random inputs of the exported signature (uint8 images, speeds, target points, one-hot commands)."""
    g = torch.Generator().manual_seed(seed)
    height, width = image_size
    image = torch.randint(0, 256, (batch_size, 3, height, width), dtype=torch.uint8, generator=g)
    speed = torch.rand(batch_size, generator=g) * 10
    target_point = torch.randn(batch_size, 2, generator=g) * 5 + torch.tensor([12.0, 0.0])
    command = torch.eye(NUM_COMMANDS)[torch.randint(0, NUM_COMMANDS, (batch_size,), generator=g)]
    return tuple(t.to(device) for t in (image, speed, target_point, command))  # type: ignore[return-value]


@dataclass
class ExportResult:
    path: Path
    method: str
    """``export`` (torch.export .pt2) or ``torchscript``."""
    max_abs_diff: dict[int, float]
    """Largest |exported - eager| waypoint difference per checked batch size."""
    fallback_reason: str | None = None


def _torch_export(module: PolicyPath, inputs: tuple[Tensor, ...]) -> Any:
    batch = torch.export.Dim("batch", min=1, max=4096)
    shapes = {"image": {0: batch}, "speed": {0: batch}, "target_point": {0: batch}, "command": {0: batch}}
    return torch.export.export(module, inputs, dynamic_shapes=shapes, strict=False)


def _reference(
    policy: nn.Module, expert_index: int | None, inputs: tuple[Tensor, ...]
) -> tuple[Tensor, Tensor]:
    """The eager policy's own outputs (its ``forward``, not :class:`PolicyPath`) for the parity check."""
    image, speed, target_point, command = inputs
    batch = {IMAGE: image, SPEED: speed, TARGET_POINT: target_point, COMMAND: command}
    if expert_index is None:
        output = policy(batch)
        return output.waypoints, output.routing.assignment
    every = policy(batch, all_experts=True).all_experts.waypoints
    return every[expert_index], torch.full_like(speed, expert_index, dtype=torch.long)


def check_parity(
    run: Any, module: PolicyPath, image_size: tuple[int, int], atol: float = 1e-5, device: str = "cpu"
) -> dict[int, float]:
    """``run`` (an exported program's callable) against the eager policy on random inputs at batch 1 and 4:
    the same expert per sample and waypoints within ``atol``; returns the largest difference per batch size."""
    diffs = {}
    for batch_size in (1, 4):
        inputs = example_inputs(batch_size, image_size, seed=100 + batch_size, device=device)
        with torch.no_grad():
            ref_wp, ref_idx = _reference(module.policy, module.expert_index, inputs)
            out_wp, out_idx = run(*inputs)
        diff = float((out_wp - ref_wp).abs().max())
        diffs[batch_size] = diff
        if not torch.equal(out_idx.long(), ref_idx.long()):
            raise ExportError(
                f"exported program picks other experts than the eager policy at batch {batch_size}: "
                f"{out_idx.tolist()} vs {ref_idx.tolist()}"
            )
        if not diff <= atol:
            raise ExportError(
                f"exported waypoints differ from the eager policy by {diff:.3g} > {atol} at batch {batch_size}"
            )
    return diffs


def export_policy(
    policy: nn.Module,
    out: str | Path,
    expert: str = ROUTED,
    image_size: tuple[int, int] = (256, 900),
    method: str = "auto",
    metadata: dict[str, Any] | None = None,
    atol: float = 1e-5,
    device: str = "cpu",
) -> ExportResult:
    """Export ``policy``'s ``expert`` path (or ``"routed"``) to ``out`` and check it against the eager policy.

    Raises:
        ExportError: unknown expert or method, an export that fails (``method="export"``) or does not match.
    """
    if method not in METHODS:
        raise ExportError(f"--method {method!r}: choose one of {', '.join(METHODS)}")
    out = Path(out)
    module = PolicyPath(policy.to(device), expert).eval()
    image_size = (int(image_size[0]), int(image_size[1]))
    inputs = example_inputs(2, image_size, device=device)
    meta = {
        "format_version": FORMAT_VERSION,
        "expert": expert,
        "expert_names": list(policy.expert_names),
        "image_size": list(image_size),
        "inputs": {
            "image": "uint8 [B, 3, H, W] RGB",
            "speed": "float32 [B] m/s",
            "target_point": "float32 [B, 2] ego (forward, right) m",
            "command": "float32 [B, 6] one-hot RoadOption",
        },
        "outputs": {"waypoints": "float32 [B, K, 2] ego (forward, right) m", "expert_index": "int64 [B]"},
        **(metadata or {}),
    }
    fallback_reason = None
    with torch.no_grad():
        if method in ("export", "auto"):
            try:
                program = _torch_export(module, inputs)
            except (
                Exception
            ) as exc:  # torch.export raises many types (Unsupported, UserError, GuardOnDataDependent)
                if method == "export":
                    first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
                    raise ExportError(f"torch.export failed: {type(exc).__name__}: {first[:300]}") from None
                fallback_reason = f"{type(exc).__name__}: {(str(exc).strip().splitlines() or [''])[0][:200]}"
            else:
                diffs = check_parity(program.module(), module, image_size, atol, device)
                meta["method"] = "export"
                buffer = io.BytesIO()
                torch.export.save(program, buffer, extra_files={METADATA: json.dumps(meta)})
                _write_program(out, buffer)
                return ExportResult(out, "export", diffs)
        with (
            warnings.catch_warnings()
        ):  # TorchScript's deprecation notices; the parity check below is the test
            warnings.simplefilter("ignore", FutureWarning)
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            traced = torch.jit.trace(module, inputs, check_trace=False)
        diffs = check_parity(traced, module, image_size, atol, device)
        meta["method"] = "torchscript"
        if fallback_reason:
            meta["fallback_reason"] = fallback_reason
        buffer = io.BytesIO()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            torch.jit.save(traced, buffer, _extra_files={METADATA: json.dumps(meta)})
        _write_program(out, buffer)
        return ExportResult(out, "torchscript", diffs, fallback_reason)


def _write_program(out: Path, buffer: io.BytesIO) -> None:
    """The serialized program, written through moedrive's one atomic writer.

    torch's zip writer only ever writes to memory here: writing by path, a full disk made it abort the
    process (exit 134) and leave a partial file; now a failed write raises
    :class:`moedrive.runs.FileWriteError` (one line naming ``out``; an earlier ``out`` is kept).
    """
    from moedrive.runs import atomic_write_bytes

    atomic_write_bytes(out, buffer.getvalue(), what="exported policy")


def load_exported(path: str | Path, device: str = "cpu") -> tuple[Any, dict[str, Any]]:
    """``(callable, metadata)`` of a file written by :func:`export_policy` (either method). The callable takes
    ``(image, speed, target_point, command)`` and returns ``(waypoints, expert_index)``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"exported policy {str(path)!r} does not exist")
    extra = {METADATA: ""}
    import zipfile

    try:
        with zipfile.ZipFile(path) as archive:
            is_pt2 = any(name.endswith("archive_format") for name in archive.namelist())
    except zipfile.BadZipFile:
        raise ExportError(
            f"{path}: not an exported policy (neither a torch.export archive nor TorchScript)"
        ) from None
    if is_pt2:
        program = torch.export.load(path, extra_files=extra)
        module = program.module()
        return (module.to(device) if device != "cpu" else module), json.loads(extra[METADATA] or "{}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        module = torch.jit.load(str(path), map_location=device, _extra_files=extra)
    return module, json.loads(extra[METADATA] or "{}")


def main(argv: list[str] | None = None) -> int:
    """``moedrive export``: write a checkpoint's policy (one expert, or routed) as a deployable program."""
    parser = argparse.ArgumentParser(prog="moedrive export", description=main.__doc__)
    parser.add_argument("--ckpt", required=True, help="moedrive checkpoint (RUN/checkpoints/last.ckpt)")
    parser.add_argument("--expert", default=ROUTED, help=f"an expert's name, or {ROUTED!r} (default)")
    parser.add_argument(
        "--out", required=True, help="output file (.pt2 for torch.export, .pt for TorchScript)"
    )
    parser.add_argument(
        "--method", choices=METHODS, default="auto", help="auto: torch.export, else TorchScript"
    )
    parser.add_argument("--tau", type=float, default=None, help="override the router's uncertainty threshold")
    parser.add_argument("--atol", type=float, default=1e-5, help="largest allowed |exported - eager| (m)")
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args(argv)
    from moedrive.runs import FileWriteError

    try:
        return _export(args)
    except FileWriteError as exc:  # a full disk: one line naming the file, the earlier one kept
        print(f"moedrive export: error: {exc}", file=sys.stderr)
        return 1


def _export(args: argparse.Namespace) -> int:
    from moedrive.inference import load_policy

    ckpt = Path(args.ckpt).expanduser()
    if not ckpt.exists():
        raise ExportError(f"--ckpt {args.ckpt}: no such file")
    if not ckpt.is_file():
        raise ExportError(f"--ckpt {args.ckpt}: not a file (a checkpoint such as RUN/checkpoints/last.ckpt)")
    if not math.isfinite(args.atol) or args.atol < 0:
        raise ExportError(f"--atol {args.atol}: must be a finite number >= 0")
    if args.tau is not None and not math.isfinite(args.tau):
        raise ExportError(f"--tau {args.tau}: must be a finite number")
    out = Path(args.out)
    if out.is_dir():
        raise ExportError(f"--out {args.out}: is a folder; give a file name such as {out / 'policy.pt2'}")
    try:
        policy, checkpoint = load_policy(args.ckpt, {"tau": args.tau} if args.tau is not None else None)
    except (FileNotFoundError, IsADirectoryError) as exc:
        raise ExportError(f"--ckpt {args.ckpt}: {exc}") from None
    dataset = (checkpoint.get("datamodule_hyper_parameters") or {}).get("dataset") or {}
    if dataset.get("image_size") is None:
        raise ExportError(f"{args.ckpt}: records no data.dataset.image_size")
    result = export_policy(
        policy,
        args.out,
        expert=args.expert,
        image_size=tuple(dataset["image_size"]),
        method=args.method,
        metadata={"checkpoint": str(args.ckpt), "crop": dataset.get("crop"), "tau_override": args.tau},
        atol=args.atol,
        device=args.device,
    )
    diffs = ", ".join(f"batch {b}: {d:.2e}" for b, d in result.max_abs_diff.items())
    print(
        f"exported {args.expert} path with {result.method} to {result.path} (max |exported - eager| {diffs})"
    )
    if result.fallback_reason:
        print(f"torch.export failed ({result.fallback_reason}); wrote TorchScript instead", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

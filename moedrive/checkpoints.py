"""The one checkpoint reader: every checkpoint moedrive reads goes through :func:`load_torch_file`.

Torch alone (no Lightning, no model code), so every layer may use it: training (resume), the models
(``model.init_from``, a backbone's weights file), inference, export and the CLI tools.

* :func:`load_torch_file` is ``torch.load(weights_only=True)`` on CPU with one-line errors naming the file: a
  checkpoint that holds pickled Python objects (a class, a function) is refused, since moedrive never unpickles
  code, and :func:`convert_checkpoint` re-saves one from a trusted source with plain types only (the refusal
  says how).
* :func:`read_checkpoint` adds the checks of a checkpoint moedrive wrote: a dict whose tensors match the content
  hash stored with it; :func:`load_checkpoint` also wants the model config and the weights.
* The content hash: a checkpoint whose zip structure is intact can still hold wrong bytes (a disk or copy error,
  a file zeroed in place), which ``torch.load`` reads without complaint. Every checkpoint moedrive writes
  carries, under :data:`INTEGRITY_KEY`, the SHA-256 of all its tensors (each one's place in the checkpoint,
  dtype, shape and bytes, in a fixed order); :func:`content_problem` recomputes it on load. A checkpoint without
  the key (written by another tool) is accepted as it is.
"""

from __future__ import annotations

import enum
import hashlib
import json
import pickle
import re
import shlex
from collections.abc import Iterator, Mapping
from dataclasses import fields, is_dataclass
from pathlib import Path, PurePath
from typing import Any

import numpy as np
import torch
from torch import Tensor

from moedrive.errors import UserError

POLICY_PREFIX = "policy."
"""The LightningModule keeps the policy as ``self.policy``: its state-dict keys carry this prefix."""

#: Where the hash lives in a checkpoint: ``{"sha256": <hex>, "tensors": <count>, "bytes": <total>}``.
INTEGRITY_KEY = "moedrive_integrity"
_CHUNK = 64 << 20  # bytes hashed at once (a large tensor is not copied whole to the CPU)


class CheckpointError(UserError):
    """A checkpoint moedrive cannot use; the message (one line) names the file. The CLI prints it as
    ``moedrive: error: ...`` with exit status 2."""

    def __init__(self, message: str, reason: str | None = None) -> None:
        super().__init__(message)
        self.reason = reason or message
        """The cause alone, without the file's name (a caller that words its own line uses it)."""


class CheckpointRefusedError(CheckpointError):
    """A checkpoint that holds pickled Python objects (refused: moedrive never unpickles code)."""


# --- the content hash --------------------------------------------------------------------------------------------


def _tensors(value: Any, where: str = "") -> Iterator[tuple[str, torch.Tensor]]:
    """Every tensor in a checkpoint's nested dicts and lists, with its path, in a fixed order."""
    if isinstance(value, torch.Tensor):
        yield where, value
    elif isinstance(value, Mapping):
        items = [(str(k), v) for k, v in value.items() if not (where == "" and k == INTEGRITY_KEY)]
        for key, item in sorted(items, key=lambda kv: kv[0]):
            yield from _tensors(item, f"{where}/{key}")
    elif isinstance(value, list | tuple):
        for i, item in enumerate(value):
            yield from _tensors(item, f"{where}[{i}]")


def _update(digest: Any, tensor: torch.Tensor) -> int:
    tensor = tensor.detach()
    if tensor.layout != torch.strided or tensor.is_quantized:  # hashed through a dense copy
        tensor = tensor.to_dense() if tensor.layout != torch.strided else tensor.dequantize()
    flat = tensor.reshape(-1)
    if flat.numel() == 0:
        return 0
    if not flat.is_contiguous():
        flat = flat.contiguous()
    raw = flat.view(torch.uint8)
    for begin in range(0, raw.numel(), _CHUNK):
        digest.update(memoryview(raw[begin : begin + _CHUNK].cpu().numpy()))
    return int(raw.numel())


def content_hash(checkpoint: Mapping[str, Any]) -> dict[str, Any]:
    """The :data:`INTEGRITY_KEY` record of ``checkpoint`` (every tensor but the record itself)."""
    digest = hashlib.sha256()
    count = total = 0
    for where, tensor in _tensors(checkpoint):
        digest.update(f"{where}|{tensor.dtype}|{tuple(tensor.shape)}\n".encode())
        total += _update(digest, tensor)
        count += 1
    return {"sha256": digest.hexdigest(), "tensors": count, "bytes": total}


def add_content_hash(checkpoint: dict[str, Any]) -> dict[str, Any]:
    """Store :func:`content_hash` in ``checkpoint`` (in place) before it is written; returns the record."""
    record = content_hash(checkpoint)
    checkpoint[INTEGRITY_KEY] = record
    return record


def content_problem(checkpoint: Mapping[str, Any]) -> str | None:
    """None when ``checkpoint``'s tensors match its stored hash (or it stores none); else a short reason."""
    stored = checkpoint.get(INTEGRITY_KEY) if isinstance(checkpoint, Mapping) else None
    if stored is None:
        return None
    if not isinstance(stored, Mapping) or not isinstance(stored.get("sha256"), str):
        return f"its {INTEGRITY_KEY} record is malformed"
    found = content_hash(checkpoint)
    if found["sha256"] == stored["sha256"]:
        return None
    if found["tensors"] != stored.get("tensors"):
        return f"it holds {found['tensors']} tensors where {stored.get('tensors')} were written"
    return (
        f"its tensor bytes changed since it was written (sha256 {found['sha256'][:12]}..., "
        f"written {str(stored['sha256'])[:12]}...)"
    )


# --- reading -----------------------------------------------------------------------------------------------------


def conversion_command(path: str | Path, out: str | Path | None = None) -> str:
    """The one-line shell command that re-saves ``path`` with plain types (see :func:`convert_checkpoint`)."""
    path = Path(path)
    out = Path(out) if out is not None else path.with_name(f"{path.stem}.plain{path.suffix or '.ckpt'}")
    # double-quoted Python literals inside a single-quoted shell word: readable for ordinary paths, exact for any
    src, dst = json.dumps(str(path)), json.dumps(str(out))
    code = f"from moedrive.inference import convert_checkpoint; convert_checkpoint({src}, {dst})"
    return f"python -c {shlex.quote(code)}"


def _refusal(path: Path, exc: BaseException) -> str:
    found = re.search(r"GLOBAL ([\w.]+)", str(exc)) or re.search(r"global[: ]+([\w.]+)", str(exc))
    what = f" ({found.group(1)})" if found else ""
    return (
        f"{path}: refused: it contains pickled Python objects{what}; moedrive never loads pickled code. "
        f"If you trust its source, convert it once with: {conversion_command(path)}"
    )


def _first_line(exc: BaseException) -> str:
    return str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__


def load_torch_file(path: str | Path, mmap: bool = False) -> Any:
    """``torch.load(path, weights_only=True)`` on CPU (``mmap``: tensors mapped, not read), errors in one line.

    Raises:
        FileNotFoundError: no such file.
        CheckpointRefusedError: the file pickles Python objects (the message gives the conversion command).
        CheckpointError: not a readable torch file (truncated, another format); ``reason`` is torch's first line.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {str(path)!r} does not exist")
    try:
        return torch.load(path, map_location="cpu", weights_only=True, mmap=mmap)
    except pickle.UnpicklingError as exc:
        raise CheckpointRefusedError(_refusal(path, exc), _first_line(exc)) from None
    except Exception as exc:  # noqa: BLE001 - torch raises RuntimeError, EOFError, OSError, ValueError, ...
        first = _first_line(exc)
        raise CheckpointError(
            f"{path}: cannot read the checkpoint (truncated or not a torch file): {first}", first
        ) from None


def read_checkpoint(path: str | Path, mmap: bool = False) -> dict[str, Any]:
    """A checkpoint dict read with :func:`load_torch_file`, its tensors checked against its content hash.

    Raises:
        FileNotFoundError, CheckpointRefusedError, CheckpointError: as :func:`load_torch_file`; also a
            CheckpointError when the file holds no dict or its tensors changed since it was written.
    """
    checkpoint = load_torch_file(path, mmap=mmap)
    if not isinstance(checkpoint, dict):
        raise CheckpointError(f"{path}: expected a checkpoint dict, got {type(checkpoint).__name__}")
    problem = content_problem(checkpoint)
    if problem:
        raise CheckpointError(f"{path}: the checkpoint is damaged: {problem}")
    return checkpoint


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """A moedrive checkpoint (see :func:`read_checkpoint`) with its ``hyper_parameters.model`` and weights."""
    checkpoint = read_checkpoint(path)
    hparams = checkpoint.get("hyper_parameters")
    if not isinstance(hparams, dict) or not isinstance(hparams.get("model"), dict):
        raise CheckpointError(f"{path}: not a moedrive checkpoint (no hyper_parameters.model)")
    if not isinstance(checkpoint.get("state_dict"), dict):
        raise CheckpointError(f"{path}: not a moedrive checkpoint (no state_dict)")
    return checkpoint


def policy_state_dict(checkpoint: Mapping[str, Any], path: str | Path = "checkpoint") -> dict[str, Tensor]:
    """The policy's weights of a Lightning-written checkpoint (the ``policy.`` keys, prefix stripped)."""
    state = checkpoint["state_dict"]
    out = {k[len(POLICY_PREFIX) :]: v for k, v in state.items() if k.startswith(POLICY_PREFIX)}
    if not out:
        raise CheckpointError(
            f"{path}: state_dict has no '{POLICY_PREFIX}*' keys (have {sorted(state)[:5]} ...)"
        )
    return out


# --- converting a trusted pickled checkpoint ---------------------------------------------------------------------


def _to_plain(value: Any, where: str) -> Any:
    if isinstance(value, Tensor):
        return value.detach().cpu()
    if value is None or isinstance(value, bool | int | float | str | bytes | torch.dtype | torch.device):
        return value
    if isinstance(value, np.ndarray):
        return torch.from_numpy(np.array(value))
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, PurePath):
        return str(value)
    from omegaconf import DictConfig, ListConfig, OmegaConf  # Hydra configs -> dicts and lists

    if isinstance(value, DictConfig | ListConfig):
        return _to_plain(OmegaConf.to_container(value, resolve=True), where)
    if isinstance(value, Mapping):
        return {k if isinstance(k, int) else str(k): _to_plain(v, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, tuple | list | set | frozenset):
        items = [_to_plain(v, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if isinstance(value, tuple) else items
    if is_dataclass(value) and not isinstance(value, type):
        return {f.name: _to_plain(getattr(value, f.name), f"{where}.{f.name}") for f in fields(value)}
    if isinstance(value, enum.Enum):
        return _to_plain(value.value, where)
    raise CheckpointError(
        f"checkpoint key {where or '<root>'!r}: cannot convert a {type(value).__module__}.{type(value).__qualname__} "
        f"to plain types; remove it from the checkpoint first"
    )


def convert_checkpoint(src: str | Path, dst: str | Path) -> Path:
    """Re-save a checkpoint **from a trusted source** with plain types only, so moedrive can read it.

    This is the one place that unpickles (``weights_only=False``): it runs whatever code the file names, which is
    why moedrive never does it on its own. Tensors, numbers, strings, lists, tuples and dicts are kept; OmegaConf
    configs, dataclasses, paths, enums and numpy values become their plain equivalents; anything else stops the
    conversion naming its key. The result is verified by reading it back with ``weights_only=True``.
    """
    src, dst = Path(src), Path(dst)
    raw = torch.load(src, map_location="cpu", weights_only=False)
    plain = _to_plain(raw, "")
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(f".{dst.name}.tmp")
    torch.save(plain, tmp)
    tmp.replace(dst)
    read_checkpoint(dst)
    return dst

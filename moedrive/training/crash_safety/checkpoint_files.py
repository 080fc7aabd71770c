"""Checkpoint files no crash can spoil: atomic writes, ``last-prev.ckpt``, and the resume rule.

:class:`AtomicCheckpointIO` writes every checkpoint to a temporary file in its own folder, fsyncs and renames it;
before replacing ``last.ckpt`` it keeps the previous one as ``last-prev.ckpt``; it refuses to write weights that
are not finite, and stores the content hash every load checks (:mod:`moedrive.checkpoints`).
:func:`resume_checkpoint` picks the newest intact checkpoint.
"""

from __future__ import annotations

import logging
import os
import shutil
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.fabric.plugins import TorchCheckpointIO

from moedrive.checkpoints import CheckpointError, add_content_hash, content_problem, load_torch_file
from moedrive.runs import atomic_open, remove_stale_temp_files, temp_path_for
from moedrive.training.crash_safety.errors import CheckpointWriteError, DamagedCheckpoint, Diverged

log = logging.getLogger("moedrive")

LAST = "last.ckpt"
LAST_PREV = "last-prev.ckpt"
BEST = "best.ckpt"
#: Keys a checkpoint needs for ``fit`` to resume from it (weights alone suffice for test/validate/predict).
RESUME_KEYS = ("state_dict", "loops", "optimizer_states", "global_step", "epoch")


def nonfinite_weights(state_dict: Mapping[str, Any]) -> list[str]:
    """Names of floating-point tensors in ``state_dict`` holding a NaN or an infinity."""
    names = [k for k, v in state_dict.items() if isinstance(v, torch.Tensor) and v.is_floating_point()]
    if not names:
        return []
    flags = torch.stack([torch.isfinite(state_dict[k]).all().to("cpu") for k in names])
    return [k for k, ok in zip(names, flags.tolist()) if not ok]


def last_checkpoint_note(trainer: L.Trainer) -> str:
    """Which checkpoint is left to resume from (the step-wise or epoch-end ``last.ckpt``, else any)."""
    paths = []
    for cb in trainer.checkpoint_callbacks:
        if getattr(cb, "dirpath", None):
            paths.append(Path(cb.dirpath) / LAST)
        paths += [
            Path(p) for p in (getattr(cb, "last_model_path", ""), getattr(cb, "best_model_path", "")) if p
        ]
    existing = [p for p in paths if p.is_file()]
    if not existing:
        return "no checkpoint was written"
    return f"no checkpoint was written at this step; the last one is {existing[0]}"


def _zip_intact(path: Path) -> bool:
    """Cheap check: a torch zip checkpoint whose central directory (at the end of the file) is readable."""
    try:
        with zipfile.ZipFile(path) as archive:
            return bool(archive.namelist())
    except (OSError, zipfile.BadZipFile):
        return False


_DAMAGED: set[tuple[int, int, int, int]] = (
    set()
)  # files this process found damaged: (dev, inode, size, mtime)


def _identity(path: Path) -> tuple[int, int, int, int] | None:
    try:
        st = path.stat()
    except OSError:
        return None
    return (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)


def _note_damaged(path: Path) -> None:
    identity = _identity(path)
    if identity is not None:
        _DAMAGED.add(identity)


def _keep_previous(path: Path) -> None:
    """Keep the current ``last.ckpt`` as ``last-prev.ckpt`` (hard link, else copy) before it is replaced.

    Not a damaged one: a truncated file, or one that the resume found damaged (its tensors zeroed, say) -- the
    intact ``last-prev.ckpt`` it resumed from stays the fallback.
    """
    if not path.exists() or not _zip_intact(path) or _identity(path) in _DAMAGED:
        return
    prev = path.with_name(LAST_PREV)
    temp = temp_path_for(prev)
    temp.unlink()
    try:
        os.link(path, temp)
    except OSError:
        shutil.copy2(path, temp)
    os.replace(temp, prev)


class AtomicCheckpointIO(TorchCheckpointIO):
    """Lightning's torch checkpoint IO, written so that no crash leaves a truncated checkpoint behind.

    ``torch.save`` goes to a temporary file in the checkpoint's folder (same filesystem: the rename is atomic),
    which is fsynced and renamed over the target; ``last.ckpt``'s previous version is kept as
    ``last-prev.ckpt``. A failed write (``ENOSPC``...) removes the temporary file, leaves the previous checkpoint
    as it was and raises :class:`CheckpointWriteError`. Weights that are not finite are never written.
    """

    def save_checkpoint(
        self, checkpoint: dict[str, Any], path: str | Path, storage_options: Any | None = None
    ) -> None:
        if "://" in str(path):  # a remote filesystem: fsspec's own semantics
            return super().save_checkpoint(checkpoint, path, storage_options)
        path = Path(path)
        bad = nonfinite_weights(checkpoint.get("state_dict", {}))
        if bad:
            raise Diverged(
                f"refusing to write {path}: non-finite weights at step {checkpoint.get('global_step')} "
                f"({', '.join(bad[:3])}{' ...' if len(bad) > 3 else ''})"
            )
        add_content_hash(checkpoint)  # verified by every load (inspect_checkpoint, moedrive.inference)
        keep_previous = (lambda: _keep_previous(path)) if path.name == LAST else None
        with atomic_open(
            path, "checkpoint", before_commit=keep_previous, error=CheckpointWriteError
        ) as handle:
            torch.save(checkpoint, handle)

    def load_checkpoint(self, path: str | Path, *args: Any, **kwargs: Any) -> dict[str, Any]:
        """Lightning's load, refusing a checkpoint whose tensors do not match their content hash."""
        checkpoint = super().load_checkpoint(path, *args, **kwargs)
        problem = content_problem(checkpoint) if isinstance(checkpoint, dict) else None
        if problem:
            raise DamagedCheckpoint(f"checkpoint {path} is damaged: {problem}")
        return checkpoint


@dataclass(frozen=True)
class CheckpointInfo:
    path: Path
    global_step: int
    epoch: int


def inspect_checkpoint(path: str | Path, for_resume: bool = False) -> CheckpointInfo:
    """Read ``path`` (weights only) and check it; raises :class:`DamagedCheckpoint` with a one-line reason."""
    path = Path(path)
    try:
        checkpoint = load_torch_file(path, mmap=True)
    except FileNotFoundError:
        raise DamagedCheckpoint(f"checkpoint {path} does not exist") from None
    except CheckpointError as exc:  # unreadable (truncated, not a torch file) or refused (pickled code)
        size = path.stat().st_size if path.exists() else 0
        raise DamagedCheckpoint(f"checkpoint {path} is damaged ({size} bytes, {exc.reason[:160]})") from None
    if not isinstance(checkpoint, dict) or "state_dict" not in checkpoint:
        raise DamagedCheckpoint(f"{path} is not a Lightning checkpoint (no state_dict)")
    problem = content_problem(checkpoint)
    if problem:
        raise DamagedCheckpoint(f"checkpoint {path} is damaged: {problem}")
    missing = [k for k in RESUME_KEYS if k not in checkpoint] if for_resume else []
    if missing:
        raise DamagedCheckpoint(f"checkpoint {path} cannot resume training: it has no {', '.join(missing)}")
    bad = nonfinite_weights(checkpoint["state_dict"])
    if bad:
        raise DamagedCheckpoint(f"checkpoint {path} holds non-finite weights ({', '.join(bad[:3])})")
    return CheckpointInfo(path, int(checkpoint.get("global_step", -1)), int(checkpoint.get("epoch", -1)))


def resume_checkpoint(checkpoints: str | Path, first: str | Path | None = None) -> CheckpointInfo | None:
    """The checkpoint ``fit`` resumes from: ``first`` (default ``last.ckpt``) when intact, else the intact one
    with the highest step among ``last-prev.ckpt`` and ``best.ckpt``. A damaged file (truncated, its tensors
    not matching their content hash, non-finite weights) or a missing ``first`` is named in one warning line,
    and so is the checkpoint used instead. None when the folder has no checkpoint; :class:`DamagedCheckpoint`
    (one line) when it has checkpoints but none to resume from -- never a silent restart over them."""
    folder = Path(checkpoints)
    remove_stale_temp_files(folder)
    first = Path(first) if first is not None else folder / LAST
    fallbacks = [p for p in (folder / LAST_PREV, folder / BEST) if p != first and p.exists()]
    if not first.exists() and not fallbacks:
        others = sorted(p.name for p in folder.glob("*.ckpt")) if folder.is_dir() else []
        if others:
            raise DamagedCheckpoint(
                f"{folder} holds checkpoints ({', '.join(others[:4])}) but no {first.name}, {LAST_PREV} or {BEST} "
                f"to resume from; resume one with ckpt_path=..., or start over with resume=false"
            )
        return None
    problems: list[str] = []
    if first.exists():
        try:
            return inspect_checkpoint(first, for_resume=True)
        except DamagedCheckpoint as exc:
            problems.append(str(exc))
            _note_damaged(first)
            log.warning("%s", exc)
    else:
        problems.append(f"checkpoint {first} is missing")
        log.warning("checkpoint %s is missing", first)
    intact = []
    for path in fallbacks:
        try:
            intact.append(inspect_checkpoint(path, for_resume=True))
        except DamagedCheckpoint as exc:
            problems.append(str(exc))
            _note_damaged(path)
            log.warning("%s", exc)
    if not intact:
        raise DamagedCheckpoint(
            f"no intact checkpoint to resume from in {folder}: {'; '.join(problems)}. "
            f"Start over with resume=false (or move the folder away)"
        )
    chosen = max(intact, key=lambda info: info.global_step)
    log.warning("resuming from %s (step %d) instead", chosen.path, chosen.global_step)
    return chosen

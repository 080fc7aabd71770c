"""Divergence: training stops at the first non-finite loss or validation figure, naming the step and the terms."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import lightning as L
import numpy as np
import torch

from moedrive.training.crash_safety.checkpoint_files import last_checkpoint_note
from moedrive.training.crash_safety.errors import Diverged


def _nonfinite_terms(metrics: Mapping[str, Any], prefix: str) -> dict[str, float]:
    bad = {}
    for key, value in metrics.items():
        if not key.startswith(prefix):
            continue
        number = float(value.detach().float().cpu()) if isinstance(value, torch.Tensor) else value
        if isinstance(number, float) and not np.isfinite(number):
            bad[key] = number
    return bad


def _where(trainer: L.Trainer) -> str:
    batch = int(trainer.fit_loop.epoch_loop.batch_progress.current.ready) - 1
    return f"step {int(trainer.global_step)} (epoch {int(trainer.current_epoch)}, batch {max(batch, 0)})"


class DivergenceGuard(L.Callback):
    """Stops training at the first non-finite loss, before its backward pass, naming the step and the terms.

    Checked in ``on_before_backward``: the weights are still those of the previous (finite) step and no
    checkpoint of this step exists. The per-term losses (``train/traj``, ``train/feature``, ...) the module
    logged for this step name the culprit. A non-finite validation figure (``val/...``) also stops training,
    before the checkpoint callbacks of that validation run, so it never becomes ``best.ckpt`` or ``last.ckpt``.
    """

    def on_before_backward(
        self, trainer: L.Trainer, pl_module: L.LightningModule, loss: torch.Tensor
    ) -> None:
        bad = not bool(torch.isfinite(loss.detach()).all())
        if not trainer.strategy.reduce_boolean_decision(bad, all=False):
            return
        terms = _nonfinite_terms(trainer.callback_metrics, "train/")
        named = ", ".join(f"{k}={v}" for k, v in sorted(terms.items())) or f"loss={float(loss.detach())}"
        raise Diverged(
            f"training diverged: non-finite loss at {_where(trainer)}: {named}; {last_checkpoint_note(trainer)}. "
            f"Lower optimizer.lr or set trainer.gradient_clip_val"
        )

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.sanity_checking or trainer.state.fn != "fit":
            return
        terms = _nonfinite_terms(trainer.callback_metrics, "val/")
        if terms:
            named = ", ".join(f"{k}={v}" for k, v in sorted(terms.items()))
            raise Diverged(
                f"training diverged: non-finite validation figure at {_where(trainer)}: {named}; "
                f"{last_checkpoint_note(trainer)}"
            )

"""The end-of-epoch validation across a kill: a resume from a checkpoint taken before it ended runs it first."""

from __future__ import annotations

import copy
import logging
from typing import Any

import lightning as L

log = logging.getLogger("moedrive")


def _epoch_trained(trainer: L.Trainer) -> bool:
    """Whether every training batch of the current epoch has run and the epoch has not ended yet (its
    end-of-epoch validation comes next, or is under way)."""
    epochs = trainer.fit_loop.epoch_progress.current
    if not (epochs.ready == epochs.started and epochs.processed == epochs.started - 1):
        return False  # between epochs: ended (on_train_epoch_end on) or not begun (on_train_epoch_start)
    progress = trainer.fit_loop.epoch_loop.batch_progress
    total = trainer.num_training_batches
    return bool(progress.is_last_batch or (total != float("inf") and progress.current.processed >= total))


def _validation_due(trainer: L.Trainer) -> bool:
    """Whether this epoch ends with a validation (a validation loader with batches, ``check_val_every_n_epoch``)."""
    if not trainer.enable_validation:
        return False
    due = getattr(trainer.fit_loop.epoch_loop, "_should_check_val_epoch", None)
    return bool(due()) if callable(due) else True


def _progress(ready: int, started: int, processed: int, completed: int) -> dict[str, int]:
    return {"ready": ready, "started": started, "processed": processed, "completed": completed}


def rewind_to_validation_start(loops: dict[str, Any]) -> bool:
    """Turn the loop state of a checkpoint taken after an epoch's last training batch, before that epoch's
    validation ended, into Lightning's "restarted at the start of the validation" state: the resumed ``fit``
    runs the whole validation (and the best-checkpoint decision) first, then goes on with the next epoch.
    Returns whether the state was recognised and changed."""
    fit = loops.get("fit_loop") if isinstance(loops, dict) else None
    if not isinstance(fit, dict):
        return False
    batches = fit.get("epoch_loop.batch_progress")
    val = fit.get("epoch_loop.val_loop.batch_progress")
    if not isinstance(batches, dict) or not isinstance(val, dict):
        return False
    for part in ("total", "current"):  # the last batch's on_train_batch_end has run
        batches[part]["completed"] = batches[part]["processed"]
    done = int(val["total"]["completed"])
    val["total"] = _progress(
        done + 1, done + 1, done, done
    )  # a first validation batch under way: rerun it all
    val["current"] = _progress(1, 1, 0, 0)
    val["is_last_batch"] = False
    return True


class ValidationState(L.Callback):
    """Records in every checkpoint whether the epoch's validation (and the best-checkpoint decision) completed,
    and the figures of the last validation; a resume from a checkpoint taken between an epoch's last training
    batch and the end of its validation runs that validation first.

    Without it, Lightning resumes such a checkpoint (the step-wise ``last.ckpt`` of the epoch's last batch, then
    a kill during validation) past the validation: ``best.ckpt`` misses that epoch and ``metrics.json`` comes
    from a later validation. Restoring the last validation's figures lets a resumed run that has nothing left to
    train report exactly what the uninterrupted run reported (epoch and step included).
    """

    def __init__(self) -> None:
        self._trainer: L.Trainer | None = None
        self._validated_step: int | None = None  # global step of the last fit validation that ended
        self.resumed_pending: dict[str, Any] | None = None

    @property
    def state_key(self) -> str:
        return "ValidationState"

    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        self._trainer = trainer

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not trainer.sanity_checking and trainer.state.fn == "fit":
            self._validated_step = int(trainer.global_step)

    def validation_pending(self, trainer: L.Trainer) -> bool:
        if trainer.state.fn != "fit" or trainer.sanity_checking:
            return False
        if not _epoch_trained(trainer) or not _validation_due(trainer):
            return False
        return self._validated_step != int(trainer.global_step)

    def state_dict(self) -> dict[str, Any]:
        trainer = self._trainer
        if trainer is None:
            return {}
        module = trainer.lightning_module
        last = getattr(module, "last_metrics", {}).get("val") if module is not None else None
        return {
            "epoch": int(trainer.current_epoch),
            "global_step": int(trainer.global_step),
            "validation_pending": self.validation_pending(trainer),
            "last_validation": copy.deepcopy(last) if isinstance(last, dict) else None,
        }

    def on_load_checkpoint(
        self, trainer: L.Trainer, pl_module: L.LightningModule, checkpoint: dict[str, Any]
    ) -> None:
        state = (checkpoint.get("callbacks") or {}).get(self.state_key) or {}
        last = state.get("last_validation")
        if isinstance(last, dict) and isinstance(getattr(pl_module, "last_metrics", None), dict):
            pl_module.last_metrics["val"] = copy.deepcopy(last)
        if state.get("validation_pending") and rewind_to_validation_start(checkpoint.get("loops") or {}):
            self.resumed_pending = dict(state)
            log.warning(
                "the checkpoint was saved at step %s before epoch %s's validation ended: running that validation "
                "first",
                state.get("global_step"),
                state.get("epoch"),
            )

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        pass  # all of it is read in on_load_checkpoint (it needs the whole checkpoint)

"""A custom class that the refused-checkpoint tests pickle into a checkpoint (as a training script's callback
state might be). Its own module, importing nothing: the conversion command those tests run unpickles it in a
fresh interpreter, which then imports this and not a test module (and all that it imports)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class TrainingNote:
    author: str
    lr: float

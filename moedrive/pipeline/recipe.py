"""The training recipe for the embedded simulator's clips, shared by ``make demo`` and ``moedrive study``.

The learning rate (``conf/data/embedded.yaml``: 1e-3) drops to a tenth for the last epoch. Measured on the
demo's recorded clips (6 per type, 3000 samples, 5 epochs), SingleExpert over 100 calibration routes (10 per
type, first index 3000: not the study's held-out routes), two seeds each (docs/study.md, "Recipe"):

=========================  ==============  ===============
recipe                     DS seed 0 / 1   SR seed 0 / 1
=========================  ==============  ===============
lr 1e-4                    73.7 / 68.7     51 / 43
lr 1e-3                    65.8 / 75.1     39 / 62
lr 1e-3, last epoch 1e-4   82.8 / 80.3     65 / 68
=========================  ==============  ===============
"""

from __future__ import annotations

LAST_EPOCH_LR_FACTOR = 0.1


def fit_recipe(epochs: int) -> list[str]:
    """Hydra overrides: ``epochs`` epochs, the last one at ``LAST_EPOCH_LR_FACTOR`` x the learning rate."""
    if epochs < 1:
        raise ValueError(f"epochs must be >= 1, got {epochs}")
    milestones = ",".join(str(e) for e in ([epochs - 1] if epochs > 1 else []))
    return [
        f"trainer.max_epochs={epochs}",
        f"optimizer.lr_milestones=[{milestones}]",
        f"optimizer.lr_gamma={LAST_EPOCH_LR_FACTOR}",
    ]

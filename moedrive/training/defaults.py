"""The one home of the loader and optimiser defaults (torch-free: the config schema reads them too).

:class:`LoaderConfig` gives :class:`~moedrive.training.datamodule.DrivingDataModule` its keyword defaults and the
``data=<name>`` option of a dataset without a YAML preset its loader keys (:func:`moedrive.cli.schema.store_datasets`);
:class:`OptimizerConfig` is the ``optimizer`` node's schema and
:class:`~moedrive.training.module.MoEDriveModule`'s defaults. A preset in ``conf/`` may set other values for an
experiment (``conf/data/bench2drive.yaml``: the paper's batch of 96); the defaults live only here.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class LoaderConfig:
    """The loader keys of the ``data`` node (beside ``data.dataset``)."""

    batch_size: int = 32
    """Training batch size (the paper trains with 96: ``conf/data/bench2drive.yaml``)."""
    eval_batch_size: int | None = None
    """Batch size for validation/test/predict; ``None``: ``batch_size``."""
    num_workers: int = 0
    """Loader worker processes; ``-1`` picks one per spare core (at most 8)."""
    pin_memory: bool | None = None
    """Pin host memory; ``None`` pins when CUDA is available."""


@dataclass
class OptimizerConfig:
    """Adam with a step schedule; the paper's values (Adam 1e-4, weight decay 1e-7, lr halved after epoch 30)."""

    lr: float = 1.0e-4
    weight_decay: float = 1.0e-7
    lr_milestones: list[int] = field(default_factory=lambda: [30])
    """Epochs after which the learning rate is multiplied by ``lr_gamma``."""
    lr_gamma: float = 0.5

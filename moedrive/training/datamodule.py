"""The LightningDataModule: a dataset by name (``synthetic`` or ``bench2drive``) and its loaders.

The train loader is resumable (moedrive.training.crash_safety): its shuffle depends on ``(seed, epoch)`` only and
Lightning saves its position in every checkpoint, so a run resumed mid-epoch sees the same batches as an
uninterrupted one. Evaluation loaders are sequential and carry their own generator, so iterating them never
draws from the global RNG.
"""

from __future__ import annotations

import os
import signal
from typing import Any

import lightning as L
import torch
from torch.utils.data import DataLoader, Dataset

from moedrive.data import build_dataset
from moedrive.data.slots import loader_collate
from moedrive.plain import plain
from moedrive.training.crash_safety import ResumableDataLoader, ResumableSampler, StopsWorkersAtExit
from moedrive.training.defaults import LoaderConfig


def worker_init(worker_id: int) -> None:
    """Loader workers ignore preemption signals: the main process saves a checkpoint first, then shuts them down.

    A scheduler signals every process of a job; a worker dying of SIGTERM would make the main process fail
    ("DataLoader worker exited unexpectedly") before it could write ``last.ckpt``. Workers still exit when the
    main process ends (torch's shutdown, or its watchdog when the parent is gone). Lightning's worker seeding
    (``seed_everything(workers=True)``) is applied as Lightning would have added it.
    """
    for signum in (signal.SIGTERM, signal.SIGUSR1, signal.SIGUSR2):
        signal.signal(signum, signal.SIG_IGN)
    if os.environ.get("PL_SEED_WORKERS") == "1":
        from lightning.fabric.utilities.seed import pl_worker_init_function

        pl_worker_init_function(worker_id)


def auto_workers() -> int:
    """One loader worker per spare core (at most 8)."""
    return max(0, min(8, (os.cpu_count() or 1) - 1))


class DrivingDataModule(L.LightningDataModule):
    """Loaders over train / val / test splits of one dataset.

    Args:
        dataset: the dataset config node (``name`` plus the dataset's options).
        batch_size, eval_batch_size, num_workers, pin_memory: the loader options; defaults and meaning in
            :class:`~moedrive.training.defaults.LoaderConfig` (``num_workers=-1`` picks one per spare core).
        seed: the training shuffle's seed (epoch ``e`` is permuted with ``seed + e``); default: the dataset's
            ``seed`` or 0.
    """

    def __init__(
        self,
        dataset: dict[str, Any],
        batch_size: int = LoaderConfig.batch_size,
        eval_batch_size: int | None = LoaderConfig.eval_batch_size,
        num_workers: int = LoaderConfig.num_workers,
        pin_memory: bool | None = LoaderConfig.pin_memory,
        seed: int | None = None,
    ) -> None:
        super().__init__()
        dataset = plain(dataset)
        self.save_hyperparameters(
            {"dataset": dataset, "batch_size": batch_size, "eval_batch_size": eval_batch_size}
        )
        self.dataset_config = dataset
        self.batch_size = batch_size
        self.eval_batch_size = eval_batch_size or batch_size
        self.num_workers = auto_workers() if num_workers < 0 else num_workers
        self.pin_memory = torch.cuda.is_available() if pin_memory is None else pin_memory
        self.seed = int(seed if seed is not None else dataset.get("seed", 0) or 0)
        self._datasets: dict[str, Dataset] = {}

    def dataset(self, split: str) -> Dataset:
        if split not in self._datasets:
            self._datasets[split] = build_dataset(self.dataset_config, split)
        return self._datasets[split]

    def setup(self, stage: str | None = None) -> None:
        needed = {"fit": ("train", "val"), "validate": ("val",), "test": ("test",), "predict": ("test",)}
        for split in needed.get(stage or "fit", ("train", "val")):
            self.dataset(split)

    def _worker_options(self) -> dict[str, Any]:
        """The ``DataLoader`` keywords every split shares: workers, their init, pinning, the collate."""
        return {
            "num_workers": self.num_workers,
            "worker_init_fn": worker_init if self.num_workers > 0 else None,
            "pin_memory": self.pin_memory,
            "persistent_workers": self.num_workers > 0,
            "collate_fn": loader_collate(self.num_workers),
            "drop_last": False,
        }

    def _loader(self, split: str, shuffle: bool, batch_size: int) -> DataLoader:
        return StopsWorkersAtExit(
            self.dataset(split),
            batch_size=batch_size,
            shuffle=shuffle,
            **self._worker_options(),
            generator=torch.Generator().manual_seed(self.seed),
        )

    def train_dataloader(self) -> DataLoader:
        trainer = self.trainer
        world_size = int(trainer.world_size) if trainer is not None else 1
        rank = int(trainer.global_rank) if trainer is not None else 0
        dataset = self.dataset("train")
        loader = ResumableDataLoader(
            dataset,
            batch_size=self.batch_size,
            sampler=ResumableSampler(
                dataset, num_replicas=world_size, rank=rank, shuffle=True, seed=self.seed
            ),
            **self._worker_options(),
        )
        loader.trainer = trainer
        return loader

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", False, self.eval_batch_size)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", False, self.eval_batch_size)

    def predict_dataloader(self) -> DataLoader:
        return self._loader("test", False, self.eval_batch_size)

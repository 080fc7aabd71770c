"""Datasets: ``synthetic`` (procedural, for tests and a first run) and ``bench2drive`` (real-format clips).

``build_dataset(cfg, split)`` picks the dataset named by ``cfg["name"]``; splits are ``train``, ``val``, ``test``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # imported lazily: `moedrive data index` must not pay for torch
    from torch.utils.data import Dataset


def _synthetic(cfg: dict[str, Any], split: str) -> Dataset:
    from moedrive.data.synthetic import build_synthetic_dataset

    return build_synthetic_dataset(cfg, split)


def _bench2drive(cfg: dict[str, Any], split: str) -> Dataset:
    from moedrive.data.bench2drive import build_bench2drive_dataset

    return build_bench2drive_dataset(cfg, split)


DATASETS: dict[str, Callable[[dict[str, Any], str], Dataset]] = {
    "synthetic": _synthetic,
    "bench2drive": _bench2drive,
}

SPLITS = ("train", "val", "test")


def build_dataset(cfg: Mapping[str, Any], split: str) -> Dataset:
    cfg = dict(cfg)
    name = cfg.pop("name", None)
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; use one of {SPLITS}")
    if name not in DATASETS:  # a plugin's dataset (@register_dataset, moedrive.registry.DATASETS)
        from moedrive.registry import DATASETS as REGISTERED

        if name is None:
            raise ValueError(f"the dataset config needs a 'name'; registered datasets: {REGISTERED.list()}")
        return REGISTERED.build({"name": name, **cfg}, split=split)  # unknown names: a "did you mean"
    return DATASETS[name](cfg, split)

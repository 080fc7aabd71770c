"""Datasets, built only through the registry (:data:`moedrive.registry.DATASETS`): built-ins and plugins alike.

``build_dataset(cfg, split)`` builds the dataset named by ``cfg["name"]``; splits are :data:`SPLITS`.

A dataset is one file plus a config preset: the file registers its class with
``@register_dataset("<name>", config=<Config>)`` (the class is called ``(config, split)``), and
``conf/data/<name>.yaml`` sets an experiment's values (a dataset without a preset still gets ``data=<name>``,
with its config's defaults). moedrive's own datasets, the files under ``moedrive/data/``, are found by that
decorator without being imported (:mod:`moedrive.parts`), so listing and composing stay torch-free.

A dataset's config class validates its own options, with one-line errors naming ``data.dataset.<key>``:

- ``from_dict(options)`` (optional): the config from a plain mapping (its own unknown-option message);
  without it the registry's (:meth:`moedrive.registry.Registry.config_from`);
- ``check_node(node, name)`` (optional): the command line's checks of the composed ``data.dataset`` node (a
  missing value reads ``"???"``), run by ``moedrive fit`` before anything is built;
- ``validate()`` (optional): value checks of the built config, run by the same pre-flight.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # imported lazily: `moedrive data index` must not pay for torch
    from torch.utils.data import Dataset

    from moedrive.registry import Entry

SPLITS = ("train", "val", "test")
"""The splits every dataset builds (``test`` may be the validation data again, as for Bench2Drive)."""


def dataset_config(entry: Entry[Any], options: Mapping[str, Any]) -> Any:
    """The dataset's config object from its options (the ``data.dataset`` node without ``name``)."""
    from_dict = getattr(entry.config_cls, "from_dict", None)
    if callable(from_dict):
        return from_dict(options)
    from moedrive.registry import DATASETS

    return DATASETS.config_from({"name": entry.name, **options})[1]


def build_dataset(cfg: Mapping[str, Any], split: str) -> Dataset:
    """The ``split`` of the dataset that ``cfg`` names (``{"name": ..., **options}``)."""
    from moedrive.registry import DATASETS

    cfg = dict(cfg)
    name = cfg.pop("name", None)
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; use one of {SPLITS}")
    if name is None:
        raise ValueError(f"the dataset config needs a 'name'; registered datasets: {DATASETS.list()}")
    entry = DATASETS.get(str(name))  # unknown names: a "did you mean"
    return entry.cls(dataset_config(entry, cfg), split)

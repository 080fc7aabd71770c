"""One conversion of configs into plain Python containers (what checkpoints store and builders read)."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any


def plain(value: Any) -> Any:
    """OmegaConf containers (resolved), dataclass instances, mappings and sequences -> plain dicts and lists,
    all the way down, with string keys; anything else as it is."""
    if type(value).__module__.startswith("omegaconf"):  # omegaconf is imported only when one is passed
        from omegaconf import DictConfig, ListConfig, OmegaConf

        if isinstance(value, DictConfig | ListConfig):
            return OmegaConf.to_container(value, resolve=True)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return plain(dataclasses.asdict(value))
    if isinstance(value, Mapping):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [plain(v) for v in value]
    return value

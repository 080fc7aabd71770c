"""moedrive's built-in parts, declared in one place.

:mod:`moedrive.registry` loads this module by name before any plugin (``BUILTIN_PARTS_MODULE``), the way it
loads a plugin's module: the registry itself imports nothing of ``moedrive.models`` or ``moedrive.data``, and
those modules import the registry to register their parts, so there is no import cycle
(``tests/test_import_graph.py`` checks it).

- encoders, routers, experts: registered by the decorators in their modules, which importing runs;
- datasets: registered here, over the builders in ``moedrive.data``.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import moedrive.models.encoders
import moedrive.models.experts
import moedrive.models.routers  # noqa: F401 - importing the modules registers their parts
from moedrive.data.bench2drive.dataset import Bench2DriveConfig, build_bench2drive_dataset
from moedrive.data.synthetic import SyntheticConfig, SyntheticDrivingDataset
from moedrive.registry import register_dataset


@register_dataset("synthetic", config=SyntheticConfig)
def synthetic(config: SyntheticConfig, split: str) -> Any:
    """Procedural samples whose image cue reveals the scenario (tests, first runs)."""
    return SyntheticDrivingDataset(config, split)


@register_dataset("bench2drive", config=Bench2DriveConfig)
def bench2drive(config: Bench2DriveConfig, split: str) -> Any:
    """Bench2Drive-format clips (the published dataset or the embedded simulator's recordings)."""
    return build_bench2drive_dataset(dataclasses.asdict(config), split)

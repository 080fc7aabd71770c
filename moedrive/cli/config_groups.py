"""The config groups ``moedrive`` composes from: ``conf/`` (shipped as ``moedrive.conf``) and every registered part.

Registered encoders, routers and experts (plugins included) become options of their Hydra group, typed by their
config dataclass (:func:`register_parts_with_hydra`); :func:`check_group_overrides` refuses a ``group=option``
naming an option that does not exist, with a "did you mean".
"""

from __future__ import annotations

import difflib
from importlib import resources
from pathlib import Path
from typing import Any

from moedrive.errors import UserError
from moedrive.registry import ENCODERS, EXPERTS, ROUTERS, Registry, load_plugins

CONFIG_PACKAGE = "moedrive.conf"


# Hydra group -> (registry, base class the part must subclass, or None)
PART_GROUPS: dict[str, tuple[Registry[Any], str | None]] = {
    "model/image_encoder": (ENCODERS, "ImageEncoder"),
    "model/measurement_encoder": (ENCODERS, "MeasurementEncoder"),
    "model/router": (ROUTERS, None),
    "model/experts": (EXPERTS, None),
}


class ConfigSelectionError(UserError):
    pass


def config_dir() -> Path:
    return Path(str(resources.files(CONFIG_PACKAGE)))


def _group_parts(group: str) -> dict[str, Any]:
    """Registered parts selectable in a Hydra group, by name (base classes compared by name: no import)."""
    registry, base_name = PART_GROUPS[group]
    base = f"moedrive.models.encoders.{base_name}" if base_name else None
    return {entry.name: entry for entry in registry.entries() if base is None or base in entry.bases}


def register_parts_with_hydra() -> None:
    """Make every registered part (plugins included) selectable as ``model/<group>=<name>``, typed.

    Each part's config dataclass becomes the structured schema of its node (moedrive.cli.schema): the option
    itself when no YAML of the same name exists (a YAML of the same name would be "schema-matched" by Hydra,
    a deprecated path), and ``schema/<kind>/<name>`` for YAML presets to extend. Plugin datasets become
    ``data=<name>``; ``schema/loss`` and ``schema/optimizer`` type the loss weights and the optimiser.
    """
    from hydra.core.config_store import ConfigStore

    from moedrive.cli.schema import (
        share_config_store_in_copies,
        store_datasets,
        store_part,
        store_training_schemas,
    )

    load_plugins()
    share_config_store_in_copies()  # fit --help: 160 group lookups without 160 copies of the store
    store = ConfigStore.instance()
    for group, (registry, _) in PART_GROUPS.items():
        yaml_options = {p.stem for p in (config_dir() / group).glob("*.yaml")}
        for name in _group_parts(group):
            store_part(store, group, group.rsplit("/", 1)[-1], registry.get(name), name not in yaml_options)
    store_datasets(store, {p.stem for p in (config_dir() / "data").glob("*.yaml")})
    store_training_schemas(store)


def group_options(group: str) -> list[str]:
    yaml_options = {p.stem for p in (config_dir() / group).glob("*.yaml")}
    if group in PART_GROUPS:
        yaml_options |= set(_group_parts(group))
    if group == "data":  # registered datasets are options without a YAML (moedrive.cli.schema)
        from moedrive.registry import DATASETS

        yaml_options |= set(DATASETS.list())
    return sorted(yaml_options)


def known_groups() -> list[str]:
    groups = {p.relative_to(config_dir()).as_posix() for p in config_dir().rglob("*") if p.is_dir()}
    return sorted((groups | set(PART_GROUPS)) - {"__pycache__"})


def check_group_overrides(overrides: list[str]) -> None:
    """Fail early, with a "did you mean", on ``group=option`` overrides naming an option that does not exist."""
    known_groups = {p.relative_to(config_dir()).as_posix() for p in config_dir().rglob("*") if p.is_dir()}
    known_groups |= set(PART_GROUPS)
    for override in overrides:
        key, sep, value = override.lstrip("+~").partition("=")
        if not sep or key not in known_groups or key.startswith("hydra"):
            continue
        options = group_options(key)
        for choice in value.split(","):
            choice = choice.strip()
            if choice and choice not in options and not choice.startswith(("choice(", "range(", "glob(")):
                close = difflib.get_close_matches(choice, options, n=1)
                hint = f" Did you mean {close[0]!r}?" if close else ""
                raise ConfigSelectionError(
                    f"unknown option {choice!r} for config group {key!r}.{hint} Available: {', '.join(options)}"
                )

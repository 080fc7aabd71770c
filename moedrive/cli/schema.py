"""One typed config tree: every registered part's config dataclass as the schema of its Hydra node.

For each registered part (built-ins and plugins alike) a structured config -- the part's dataclass plus its
``name`` -- is stored in Hydra's ConfigStore:

- as the option ``model/<group>=<name>`` itself (e.g. ``model/router=dual_aware``), so no YAML is needed for a
  part's defaults, and a YAML preset of another name extends it (``defaults: [timm, _self_]`` in
  ``conf/model/image_encoder/small.yaml``);
- as ``schema/<kind>/<name>`` for a YAML in ``conf/`` that bears the part's own name and still wants the schema
  (``defaults: [/schema/router/dual_aware@_here_, _self_]``).

A wrong type or an unknown field then fails at composition, naming the full key:
``model.router.tau=abc`` -> "Value 'abc' of type 'str' could not be converted to Float ... full_key:
model.router.tau". Plugin datasets become ``data=<name>`` options the same way (:func:`store_datasets`).

Loss weights and the optimiser are typed too: :class:`~moedrive.training.defaults.OptimizerConfig` and
:class:`moedrive.models.losses.LossWeights` are stored as ``schema/loss`` / ``schema/optimizer`` and named in the
defaults list of ``conf/config.yaml``, which no longer repeats their values.
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Sequence
from dataclasses import MISSING, dataclass, field
from typing import Any

from moedrive.registry import Entry
from moedrive.training.defaults import LoaderConfig, OptimizerConfig

__all__ = ["LoaderConfig", "LossWeightsSchema", "OptimizerConfig", "defaults_of", "schema_class"]

SCHEMA_GROUP = "schema"


@dataclass
class LossWeightsSchema:
    """The fields of :class:`moedrive.models.losses.LossWeights` (torch-free, for composing configs; the
    module builds ``LossWeights`` from the composed node). ``tests/test_registry.py`` checks they match."""

    traj: float = 1.0
    feature: float = 0.05
    value: float = 0.001
    global_expert: float = 1.0
    adaptive: float = 1.0
    speed: float = 0.05
    speed_scale: float = 12.0


def _omegaconf_type(annotation: Any) -> Any:
    """The annotation if OmegaConf can type-check it, a close supported one (``Sequence[int]`` -> ``list[int]``),
    else ``Any`` (the value is then checked only when the part is built)."""
    from omegaconf import OmegaConf

    candidates = [annotation]
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin in (Sequence, tuple, typing.Sequence) or origin is getattr(typing, "Sequence", None):
        candidates.append(list[args[0]] if args and args[0] is not Ellipsis else list)  # type: ignore[valid-type]
    none_type = type(None)
    if args and none_type in args:  # Optional[Sequence[int]] -> Optional[list[int]]
        inner = [a for a in args if a is not none_type]
        if len(inner) == 1 and typing.get_origin(inner[0]) in (Sequence, tuple):
            inner_args = typing.get_args(inner[0])
            candidates.append(list[inner_args[0]] | None if inner_args else list | None)  # type: ignore[valid-type]
    for candidate in candidates:
        probe = dataclasses.make_dataclass("_Probe", [("x", candidate)])  # required: "???" in OmegaConf
        try:
            OmegaConf.structured(probe)
        except Exception:  # noqa: BLE001 - any OmegaConf refusal means "not checkable"
            continue
        return candidate
    return Any


def schema_class(entry: Entry[Any]) -> type:
    """A dataclass with ``name`` (defaulting to the part's name) and the fields of the part's config class.

    Not a subclass of the config class: ``__post_init__`` checks run when the part is built, with the final
    values, not on the schema's defaults.
    """
    hints = typing.get_type_hints(entry.schema_cls)
    required: list[tuple[str, Any, Any]] = []
    optional: list[tuple[str, Any, Any]] = [("name", str, field(default=entry.name))]
    for f in dataclasses.fields(entry.schema_cls):
        if not f.init:
            continue
        typ = _omegaconf_type(hints.get(f.name, Any))
        if f.default is not MISSING:
            default = f.default
            if isinstance(default, tuple):  # OmegaConf nodes hold lists
                default_list = list(default)
                optional.append((f.name, typ, field(default_factory=lambda d=default_list: list(d))))
            else:
                optional.append((f.name, typ, field(default=default)))
        elif f.default_factory is not MISSING:
            optional.append((f.name, typ, field(default_factory=f.default_factory)))
        else:
            required.append((f.name, typ, field()))
    cls_name = f"{entry.config_name}Node"
    node = dataclasses.make_dataclass(cls_name, [*required, *optional])
    node.__doc__ = f"Options of the {entry.name!r} part ({entry.module}.{entry.qualname})."
    node.__module__ = __name__
    return node


def defaults_of(entry: Entry[Any]) -> dict[str, Any]:
    """The part's node with every default (``name`` included), as plain values."""
    from omegaconf import OmegaConf

    return OmegaConf.to_container(OmegaConf.structured(schema_class(entry)))  # type: ignore[return-value]


def store_part(store: Any, group: str, kind: str, entry: Entry[Any], as_option: bool) -> None:
    """Store the part's schema as ``schema/<kind>/<name>`` and, when ``as_option``, as ``<group>/<name>``."""
    node = schema_class(entry)
    store.store(group=f"{SCHEMA_GROUP}/{kind}", name=entry.name, node=node, provider="moedrive")
    if as_option:
        store.store(group=group, name=entry.name, node=node, provider="moedrive")


def store_datasets(store: Any, yaml_options: set[str]) -> None:
    """``data=<name>`` for every registered dataset without a YAML in ``conf/data/`` (plugins' datasets).

    The option sets ``data.dataset`` to the dataset's typed defaults and the loader options to
    :class:`~moedrive.training.defaults.LoaderConfig`'s defaults (override with ``data.batch_size=...``).
    """
    from omegaconf import OmegaConf

    from moedrive.registry import DATASETS

    for entry in DATASETS.entries():
        node = schema_class(entry)
        store.store(group=f"{SCHEMA_GROUP}/dataset", name=entry.name, node=node, provider="moedrive")
        if entry.name in yaml_options:
            continue
        data = OmegaConf.create(
            {"data": {"dataset": OmegaConf.structured(node), **dataclasses.asdict(LoaderConfig())}}
        )
        store.store(group="data", name=entry.name, node=data, package="_global_", provider="moedrive")


def store_training_schemas(store: Any) -> None:
    """``schema/loss`` (LossWeights' fields) and ``schema/optimizer`` (OptimizerConfig), named by conf/config.yaml."""
    store.store(group=SCHEMA_GROUP, name="loss", node=LossWeightsSchema, provider="moedrive")
    store.store(group=SCHEMA_GROUP, name="optimizer", node=OptimizerConfig, provider="moedrive")


def share_config_store_in_copies() -> None:
    """Let Hydra's per-lookup repository copies share the one ConfigStore instead of deep-copying it.

    Hydra deep-copies its config repository for every config-group lookup (``CachingConfigRepository``), and
    the repository's structured-config source holds the whole ConfigStore (Hydra's own schemas and every part
    stored here): ``moedrive fit --help`` lists ~160 groups and spent ~5 s copying (measured 6.2 s -> 1.3 s on a
    loaded 2-core machine, the same output). Sharing is safe: the copy exists so that re-initialising the
    copy's sources does not touch the original's list, and the store is only read -- ``ConfigStore.load``
    returns a deep copy of each node it hands out.
    """
    from hydra.core.config_store import ConfigStore

    if "__deepcopy__" not in vars(ConfigStore):
        ConfigStore.__deepcopy__ = lambda self, memo: self  # type: ignore[attr-defined]

"""moedrive's built-in parts, declared in one place, without importing them.

:mod:`moedrive.registry` loads this module by name before any plugin (``BUILTIN_PARTS_MODULE``). It imports
neither torch nor the part modules: each part is declared (:meth:`moedrive.registry.Registry.declare`) by its
name, where its class lives (``module:Class``, imported when the part is first built, whose ``@register_...``
decorator then fills in the entry), its base classes by name, and a torch-free *schema*: a dataclass with the
same fields, types and defaults as the part's config class. The schema types the part's Hydra node, so
``moedrive plugins list``, ``moedrive fit --help``, shell completion and config errors answer without torch;
the real config class (with its ``__post_init__`` checks) is used when the part is built.
``tests/test_registry.py`` checks that every schema equals its config class, field for field.

- encoders, routers, experts: :data:`MODEL_PARTS`, a schema each below;
- datasets: declared in their own files (``@register_dataset`` in ``moedrive/data/``), read here without
  importing them (:func:`dataset_parts`): adding a dataset is its file and a ``conf/data/`` preset.
"""

from __future__ import annotations

import ast
import copy
import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

from moedrive.registry import REGISTRIES
from moedrive.subsets import SUBSETS
from moedrive.types import NUM_WAYPOINTS, TEACHER_FEATURE_DIM

IMAGE_ENCODER = "moedrive.models.encoders.ImageEncoder"
MEASUREMENT_ENCODER = "moedrive.models.encoders.MeasurementEncoder"
ROUTER = "moedrive.models.routers.Router"


# -- schemas: the fields of the config classes (moedrive.models.*, moedrive.data.*), without their checks ------
@dataclass
class TimmImageEncoderSchema:
    backbone: str = "resnet34"
    pretrained: bool = False
    weights_path: str | None = None
    strip_prefix: str = ""
    num_features: int = 1000
    normalize: bool = True
    normalize_order: str = "scaled"


@dataclass
class TCPMeasurementEncoderSchema:
    hidden: int = 128
    speed_scale: float = 12.0


@dataclass
class SingleRouterSchema:
    expert_name: str = "global"


@dataclass
class TopKRouterSchema:
    num_experts: int = 5
    k: int = 1
    hidden: list[int] = field(default_factory=list)
    gate_scaling: str = "value"
    name_prefix: str = "expert_"
    balance_weight: float = 0.01
    input_norm: str = "batch"


@dataclass
class ScenarioAwareRouterSchema:
    scenarios: list[str] = field(default_factory=lambda: list(SUBSETS))
    hidden: list[int] = field(default_factory=lambda: [256])
    train_routing: str = "label"
    scenario_weight: float = 1.0
    detach_input: bool = False


@dataclass
class DualAwareRouterSchema:
    scenarios: list[str] = field(default_factory=lambda: list(SUBSETS))
    hidden: list[int] = field(default_factory=lambda: [256])
    tau: float = 0.5
    global_name: str = "global"
    train_routing: str = "label"
    scenario_weight: float = 1.0
    detach_input: bool = False


@dataclass
class GRUExpertSchema:
    join: list[int] = field(default_factory=list)
    hidden: int = 256
    num_waypoints: int = NUM_WAYPOINTS
    value_head: bool = True
    feature_head: bool = True
    feature_dim: int = TEACHER_FEATURE_DIM
    value_hidden: int = 256
    dropout: float = 0.5
    dispatch: str = "auto"


@dataclass
class LoRAExpertSchema(GRUExpertSchema):
    rank: int = 8
    alpha: float = 16.0
    base_expert: str | None = "global"


class PartSpec(NamedTuple):
    """One built-in part: registry kind, name, ``module:Class``, schema, base classes (``module.Class``)."""

    kind: str
    name: str
    target: str
    schema: type
    bases: tuple[str, ...] = ()
    config: str | None = None  # ``module:Class`` of the config class; default: see :func:`config_target`


MODEL_PARTS: tuple[PartSpec, ...] = (
    PartSpec(
        "encoders",
        "timm",
        "moedrive.models.encoders:TimmImageEncoder",
        TimmImageEncoderSchema,
        (IMAGE_ENCODER,),
    ),
    PartSpec(
        "encoders",
        "tcp_measurement",
        "moedrive.models.encoders:TCPMeasurementEncoder",
        TCPMeasurementEncoderSchema,
        (MEASUREMENT_ENCODER,),
    ),
    PartSpec("routers", "single", "moedrive.models.routers:SingleRouter", SingleRouterSchema, (ROUTER,)),
    PartSpec("routers", "topk", "moedrive.models.routers:TopKRouter", TopKRouterSchema, (ROUTER,)),
    PartSpec(
        "routers",
        "scenario_aware",
        "moedrive.models.routers:ScenarioAwareRouter",
        ScenarioAwareRouterSchema,
        (ROUTER,),
    ),
    PartSpec(
        "routers", "dual_aware", "moedrive.models.routers:DualAwareRouter", DualAwareRouterSchema, (ROUTER,)
    ),
    PartSpec("experts", "gru", "moedrive.models.experts.gru:GRUExpertBank", GRUExpertSchema),
    PartSpec("experts", "lora", "moedrive.models.experts.lora:LoRAExpertBank", LoRAExpertSchema),
)
"""The encoders, routers and experts; the datasets are read from their own files (:func:`dataset_parts`)."""


def config_target(spec: PartSpec) -> str:
    """``module:Class`` of the part's config class: given, or ``<Name>Config`` beside the part's class."""
    if spec.config is not None:
        return spec.config
    module = spec.target.partition(":")[0]
    return f"{module}:{spec.schema.__name__.removesuffix('Schema')}Config"


# -- datasets: declared in their own files -------------------------------------------------------------------
DATA_PACKAGE = Path(__file__).with_name("data")
"""Where moedrive's datasets live: every file there that registers one is a built-in dataset."""
_TYPE_NAMES: dict[str, Any] = {"Any": Any, "Mapping": Mapping, "Sequence": Sequence}
"""The names a dataset config's annotations may use beyond the builtins."""


class DatasetDeclarationError(TypeError):
    """A built-in dataset's file cannot be read without importing it (names the file and the field)."""


def _is_register_dataset(node: ast.expr) -> bool:
    func = node.func if isinstance(node, ast.Call) else None
    name = func.id if isinstance(func, ast.Name) else func.attr if isinstance(func, ast.Attribute) else None
    return name == "register_dataset"


def _literal(node: ast.expr, where: str) -> Any:
    try:
        return ast.literal_eval(node)
    except ValueError:
        raise DatasetDeclarationError(
            f"{where}: the default {ast.unparse(node)} is not a literal (a built-in dataset's config is read "
            "from its file without importing it)"
        ) from None


def _schema_field(node: ast.AnnAssign, where: str) -> tuple[str, Any, Any]:
    """``(name, type, dataclasses.field)`` of one annotated config field, from its source."""
    name = node.target.id  # type: ignore[union-attr]
    where = f"{where}.{name}"
    try:
        annotation = eval(ast.unparse(node.annotation), {"__builtins__": __builtins__, **_TYPE_NAMES})  # noqa: S307
    except Exception as exc:  # noqa: BLE001 - named with the field
        raise DatasetDeclarationError(
            f"{where}: annotation {ast.unparse(node.annotation)!r}: {exc}"
        ) from None
    value = node.value
    if value is None:
        return name, annotation, field()
    is_field_call = isinstance(value, ast.Call) and getattr(value.func, "id", None) == "field"
    if not is_field_call:
        return name, annotation, field(default=_literal(value, where))
    keywords = {k.arg: k.value for k in value.keywords}  # type: ignore[union-attr]
    if "default_factory" in keywords:
        factory = keywords["default_factory"]
        body = factory.body if isinstance(factory, ast.Lambda) else factory
        template = _literal(body, where)
        return name, annotation, field(default_factory=lambda: copy.deepcopy(template))
    return name, annotation, field(default=_literal(keywords["default"], where))


def declared_datasets(path: Path, module: str) -> list[PartSpec]:
    """The datasets the file of ``module`` registers, read without importing it: ``@register_dataset("<name>",
    config=<Config>)`` on a class, with ``<Config>`` a dataclass of the same file whose defaults are literals."""
    text = path.read_text(encoding="utf-8")
    if "register_dataset(" not in text:
        return []
    tree = ast.parse(text, filename=str(path))
    classes = {node.name: node for node in tree.body if isinstance(node, ast.ClassDef)}
    specs = []
    for node in classes.values():
        for decorator in node.decorator_list:
            if not (isinstance(decorator, ast.Call) and _is_register_dataset(decorator)):
                continue
            name = ast.literal_eval(decorator.args[0])
            config = next(k.value for k in decorator.keywords if k.arg == "config")
            config_name = config.id  # type: ignore[attr-defined]
            where = f"{path.name}: {config_name}"
            fields = [
                _schema_field(item, where)
                for item in classes[config_name].body
                if isinstance(item, ast.AnnAssign) and isinstance(item.target, ast.Name)
            ]
            schema = dataclasses.make_dataclass(f"{config_name}Schema", fields)
            schema.__module__ = __name__
            target = f"{module}:{node.name}"
            specs.append(PartSpec("datasets", name, target, schema, config=f"{module}:{config_name}"))
    return specs


def dataset_parts() -> tuple[PartSpec, ...]:
    """moedrive's datasets, read from the files under ``moedrive/data/`` that register one (nothing imported:
    the schema of each is built from its config dataclass' source; ``tests/test_registry.py`` checks it equals
    the real class)."""
    root = DATA_PACKAGE.parent.parent
    return tuple(
        spec
        for path in sorted(DATA_PACKAGE.rglob("*.py"))
        for spec in declared_datasets(path, _module_name(path.relative_to(root)))
    )


def _module_name(relative: Path) -> str:
    parts = list(relative.with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _declare_all() -> None:
    for spec in BUILTIN_PARTS:
        REGISTRIES[spec.kind].declare(
            spec.name, spec.target, spec.schema, config=config_target(spec), bases=spec.bases
        )


BUILTIN_PARTS: tuple[PartSpec, ...] = MODEL_PARTS + dataset_parts()
_declare_all()

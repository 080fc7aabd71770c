"""moedrive's built-in parts, declared in one place, without importing them.

:mod:`moedrive.registry` loads this module by name before any plugin (``BUILTIN_PARTS_MODULE``). It imports
neither torch nor the part modules: each part is declared (:meth:`moedrive.registry.Registry.declare`) by its
name, where its class lives (``module:Class``, imported when the part is first built, whose ``@register_...``
decorator then fills in the entry), its base classes by name, and a torch-free *schema*: a dataclass with the
same fields, types and defaults as the part's config class. The schema types the part's Hydra node, so
``moedrive plugins list``, ``moedrive fit --help``, shell completion and config errors answer without torch;
the real config class (with its ``__post_init__`` checks) is used when the part is built.
``tests/test_registry.py`` checks that every schema equals its config class, field for field.

- encoders, routers, experts: :data:`BUILTIN_PARTS`;
- datasets: the two builders below, whose data modules are imported when a dataset is built.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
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


@dataclass
class ScenarioAwareRouterSchema:
    scenarios: list[str] = field(default_factory=lambda: list(SUBSETS))
    hidden: list[int] = field(default_factory=lambda: [256])
    train_routing: str = "label"
    scenario_weight: float = 1.0


@dataclass
class DualAwareRouterSchema:
    scenarios: list[str] = field(default_factory=lambda: list(SUBSETS))
    hidden: list[int] = field(default_factory=lambda: [256])
    tau: float = 0.5
    global_name: str = "global"
    train_routing: str = "label"
    scenario_weight: float = 1.0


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


@dataclass
class SyntheticSchema:
    num_samples: dict[str, int] = field(default_factory=lambda: {"train": 2000, "val": 400, "test": 400})
    image_size: list[int] = field(default_factory=lambda: [32, 64])
    seed: int = 0
    ambiguous_fraction: float = 0.05
    overlap_fraction: float = 0.1
    label_rule: str = "last"
    noise: float = 12.0
    teacher: bool = False
    augment: bool = False


@dataclass
class Bench2DriveSchema:
    root: str | None = None
    index_dir: str | None = None
    camera: str = "rgb_front"
    image_size: Sequence[int] = (256, 900)
    crop: Sequence[int] | None = None
    teacher: bool = True
    scenario_table: str = "bench2drive"
    label_rule: str = "duplicate"
    nan_heading: str = "zero"
    augment: bool = False
    cache: bool = True
    cache_dir: str | None = None
    max_samples: int | None = None
    val_clips: str | Sequence[str] | None = None
    index_workers: int | None = None


class PartSpec(NamedTuple):
    """One built-in part: registry kind, name, ``module:Class``, schema, base classes (``module.Class``)."""

    kind: str
    name: str
    target: str
    schema: type
    bases: tuple[str, ...] = ()
    config: str | None = None  # ``module:Class`` of the config class; default: see :func:`config_target`


BUILTIN_PARTS: tuple[PartSpec, ...] = (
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
    PartSpec(
        "datasets",
        "synthetic",
        "moedrive.parts:synthetic",
        SyntheticSchema,
        config="moedrive.data.synthetic:SyntheticConfig",
    ),
    PartSpec(
        "datasets",
        "bench2drive",
        "moedrive.parts:bench2drive",
        Bench2DriveSchema,
        config="moedrive.data.bench2drive.dataset:Bench2DriveConfig",
    ),
)


def synthetic(config: Any, split: str) -> Any:
    """Procedural samples whose image cue reveals the scenario (tests, first runs)."""
    from moedrive.data.synthetic import SyntheticDrivingDataset

    return SyntheticDrivingDataset(config, split)


def bench2drive(config: Any, split: str) -> Any:
    """Bench2Drive-format clips (the published dataset or the embedded simulator's recordings)."""
    from moedrive.data.bench2drive.dataset import build_bench2drive_dataset

    return build_bench2drive_dataset(dataclasses.asdict(config), split)


def config_target(spec: PartSpec) -> str:
    """``module:Class`` of the part's config class: given, or ``<Name>Config`` beside the part's class."""
    if spec.config is not None:
        return spec.config
    module = spec.target.partition(":")[0]
    return f"{module}:{spec.schema.__name__.removesuffix('Schema')}Config"


def _declare_all() -> None:
    for spec in BUILTIN_PARTS:
        REGISTRIES[spec.kind].declare(
            spec.name, spec.target, spec.schema, config=config_target(spec), bases=spec.bases
        )


_declare_all()

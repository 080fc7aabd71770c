"""``moedrive-lightning fit|validate|test|predict --config FILE``: Lightning's own CLI over moedrive's module.

The same LightningModule (:class:`~moedrive.training.module.MoEDriveModule`) and DataModule
(:class:`~moedrive.training.datamodule.DrivingDataModule`) as ``moedrive fit``, for users who know LightningCLI
rather than Hydra. :class:`MoEDrivePolicy` gives the module *typed* constructor arguments: the router, the expert
bank and the encoders are dataclass configs (one per registered part, plugins included, told apart by their
``name``), so ``--help`` lists every field with its type and ``--print_config`` prints a complete, editable
config::

    moedrive-lightning fit --print_config > run.yaml      # edit, then
    moedrive-lightning fit --config run.yaml
    moedrive-lightning fit --config run.yaml --model.router.tau 0.3 --trainer.max_epochs 2

Every field of the selected router, expert bank, encoders and dataset is printed with its type and default as
an end-of-line comment (``tau: 0.5  # float, default 0.5``): jsonargparse's own ``comments`` flag stops at a
union of dataclasses, which is what a part choice is.

The part dataclasses come from the registries (``Entry.config_cls`` plus ``name``, see moedrive.cli.schema); the
wrapper turns them into the plain dicts MoEDriveModule takes, so checkpoints are the same either way.
"""

# No `from __future__ import annotations`: jsonargparse reads the annotations built at import time below.

import dataclasses
import sys
import typing
from dataclasses import field
from typing import Any, Literal, Union

from moedrive.cli.schema import OptimizerConfig
from moedrive.models.acceleration import RuntimeOptions
from moedrive.models.losses import LossWeights
from moedrive.plain import plain
from moedrive.registry import DATASETS, Entry, Registry, load_plugins
from moedrive.training.datamodule import DrivingDataModule
from moedrive.training.module import MoEDriveModule


def _typed_node(entry: Entry[Any], overrides: dict[str, Any] | None = None) -> type:
    """The part's config dataclass with ``name: Literal[<its name>]`` first (what tells union members apart)."""
    hints = typing.get_type_hints(entry.config_cls)
    fields: list[tuple[str, Any, Any]] = [("name", Literal[entry.name], field(default=entry.name))]  # type: ignore[valid-type]
    for f in dataclasses.fields(entry.config_cls):
        if not f.init:
            continue
        if overrides and f.name in overrides:
            value = overrides[f.name]
            fields.append((f.name, hints[f.name], field(default_factory=lambda v=value: _copy(v))))
        elif f.default is not dataclasses.MISSING:
            fields.append((f.name, hints[f.name], field(default=f.default)))
        elif f.default_factory is not dataclasses.MISSING:
            fields.append((f.name, hints[f.name], field(default_factory=f.default_factory)))
        else:
            fields.append((f.name, hints[f.name], field(default=dataclasses.MISSING)))
    cls = dataclasses.make_dataclass(_class_name(entry), fields)
    doc = (entry.config_cls.__doc__ or "").strip()
    if not doc or doc.startswith(f"{entry.config_cls.__name__}("):  # the dataclass' generated signature
        doc = f"Options of {entry.name!r} ({entry.module}.{entry.cls.__qualname__})"
    cls.__doc__ = doc
    cls.__module__ = __name__
    setattr(sys.modules[__name__], cls.__name__, cls)  # picklable and printable by its path
    return cls


def _copy(value: Any) -> Any:
    return list(value) if isinstance(value, list | tuple) else value


def _class_name(entry: Entry[Any]) -> str:
    return "".join(p.capitalize() for p in entry.name.replace("-", "_").split("_")) + "Config"


def _choices(
    registry: Registry[Any], base: type | None = None, defaults: dict[str, dict[str, Any]] | None = None
):
    """(Union of the typed nodes of a registry's parts, {name: node class})."""
    nodes = {
        e.name: _typed_node(e, (defaults or {}).get(e.name))
        for e in registry.entries()
        if base is None or issubclass(e.cls, base)
    }
    union = Union[tuple(nodes.values())] if len(nodes) > 1 else next(iter(nodes.values()))  # noqa: UP007
    return union, nodes


def _type_name(hint: Any) -> str:
    if isinstance(hint, type) and not typing.get_args(hint):
        return hint.__name__
    return str(hint).replace("typing.", "").replace(f"{__name__}.", "")


def _field_comment(f: dataclasses.Field, hint: Any) -> str:
    if f.default is not dataclasses.MISSING:
        return f"{_type_name(hint)}, default {f.default!r}"
    if f.default_factory is not dataclasses.MISSING:
        return f"{_type_name(hint)}, default {f.default_factory()!r}"
    return f"{_type_name(hint)}, required"


def annotate_parts(text: str, parts: dict[tuple[str, ...], dict[str, type]]) -> str:
    """``text`` (a YAML config) with each part's fields commented with their type and default.

    ``parts`` maps a key path (``("model", "router")``) to the typed nodes of that choice by ``name``; a part
    whose path or name is not in ``text`` is left as it is.
    """
    from io import StringIO

    from ruamel.yaml import YAML

    yaml = YAML()
    yaml.preserve_quotes = True
    root = yaml.load(text)
    if not isinstance(root, dict):
        return text
    for path, nodes in parts.items():
        node: Any = root
        for key in path:
            node = node.get(key) if isinstance(node, dict) else None
        cls = nodes.get(node.get("name")) if isinstance(node, dict) else None
        if cls is None:
            continue
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if f.name in node and f.name != "name":
                node.yaml_add_eol_comment(_field_comment(f, hints[f.name]), f.name)
    out = StringIO()
    yaml.dump(root, out)
    return out.getvalue()


load_plugins()
from moedrive.models.encoders import ImageEncoder, MeasurementEncoder  # noqa: E402
from moedrive.registry import ENCODERS, EXPERTS, ROUTERS  # noqa: E402

# The defaults are moedrive fit's: the paper layout (per-expert join), GEMINUS routing; a small image encoder
# (the synthetic data's images are 32x64) -- select the paper's ResNet-34 with image_encoder.backbone.
PAPER_JOIN = [512, 512, 256]
ImageEncoderChoice, IMAGE_ENCODERS = _choices(
    ENCODERS, ImageEncoder, {"timm": {"backbone": "test_resnet", "pretrained": False, "num_features": 256}}
)
MeasurementEncoderChoice, MEASUREMENT_ENCODERS = _choices(ENCODERS, MeasurementEncoder)
RouterChoice, ROUTER_NODES = _choices(ROUTERS)
ExpertsChoice, EXPERT_NODES = _choices(EXPERTS, None, {n: {"join": PAPER_JOIN} for n in EXPERTS.list()})
DatasetChoice, DATASET_NODES = _choices(DATASETS)
PART_NODES: dict[tuple[str, ...], dict[str, type]] = {
    ("model", "image_encoder"): IMAGE_ENCODERS,
    ("model", "measurement_encoder"): MEASUREMENT_ENCODERS,
    ("model", "router"): ROUTER_NODES,
    ("model", "experts"): EXPERT_NODES,
    ("data", "dataset"): DATASET_NODES,
}


class MoEDrivePolicy(MoEDriveModule):
    """MoEDriveModule with typed arguments (what ``moedrive-lightning`` builds; checkpoints are the same).

    Args:
        image_encoder: the image encoder (``name`` selects the part).
        measurement_encoder: the speed / target point / command encoder.
        router: the router (``single``, ``topk``, ``scenario_aware``, ``dual_aware`` or a plugin's).
        experts: the expert bank (``gru``, ``lora`` or a plugin's).
        join: widths of the join MLP shared by router and experts; empty: each expert has its own
            (``experts.join``), the paper layout.
        speed_head: hidden widths of the speed head.
        speed_dropout: dropout before the speed head's last ReLU.
        loss: loss weights (the router's own terms are weighted in its config: ``*_weight``).
        optimizer: Adam and its step schedule.
        runtime: channels-last / bf16 / torch.compile for the image encoder.
    """

    def __init__(
        self,
        image_encoder: ImageEncoderChoice = IMAGE_ENCODERS["timm"](),  # type: ignore[valid-type]  # noqa: B008
        measurement_encoder: MeasurementEncoderChoice = MEASUREMENT_ENCODERS["tcp_measurement"](),  # type: ignore[valid-type]  # noqa: B008
        router: RouterChoice = ROUTER_NODES["dual_aware"](),  # type: ignore[valid-type]  # noqa: B008
        experts: ExpertsChoice = EXPERT_NODES["gru"](),  # type: ignore[valid-type]  # noqa: B008
        join: list[int] = [],  # noqa: B006
        speed_head: list[int] = [256, 256],  # noqa: B006
        speed_dropout: float = 0.5,
        loss: LossWeights = LossWeights(),  # noqa: B008
        optimizer: OptimizerConfig = OptimizerConfig(),  # noqa: B008
        runtime: RuntimeOptions = RuntimeOptions(),  # noqa: B008
    ) -> None:
        model = {
            "image_encoder": plain(image_encoder),
            "measurement_encoder": plain(measurement_encoder),
            "router": plain(router),
            "experts": plain(experts),
            "join": list(join),
            "speed_head": list(speed_head),
            "speed_dropout": speed_dropout,
        }
        super().__init__(
            model=model,
            loss=plain(loss),
            optimizer=plain(optimizer),
            runtime=plain(runtime),
        )


class MoEDriveData(DrivingDataModule):
    """DrivingDataModule with a typed ``dataset`` (``name`` selects a registered dataset).

    Args:
        dataset: the dataset and its options.
        batch_size: training batch size (paper: 96).
        eval_batch_size: batch size for validation/test/predict (default: ``batch_size``).
        num_workers: loader workers; ``-1`` picks one per spare core.
        pin_memory: pin host memory; ``None`` pins when CUDA is available.
    """

    def __init__(
        self,
        dataset: DatasetChoice = DATASET_NODES["synthetic"](),  # type: ignore[valid-type]  # noqa: B008
        batch_size: int = 32,
        eval_batch_size: int | None = None,
        num_workers: int = 0,
        pin_memory: bool | None = None,
    ) -> None:
        super().__init__(
            dataset=plain(dataset),
            batch_size=batch_size,
            eval_batch_size=eval_batch_size,
            num_workers=num_workers,
            pin_memory=pin_memory,
        )


#: MoEDrivePolicy's arguments that MoEDriveModule (whose hyperparameters a checkpoint stores) nests in ``model``
POLICY_MODEL_KEYS = (
    "image_encoder", "measurement_encoder", "router", "experts", "join", "speed_head", "speed_dropout",
)  # fmt: skip


def policy_arguments(hparams: dict[str, Any]) -> dict[str, Any]:
    """A checkpoint's hyperparameters (MoEDriveModule's ``model``/``loss``/``optimizer``/``runtime``, written by
    ``moedrive fit`` and ``moedrive-lightning`` alike) as MoEDrivePolicy's arguments, for ``--ckpt_path``."""
    out = {k: v for k, v in hparams.items() if k in ("loss", "optimizer", "runtime") and v is not None}
    model = hparams.get("model") or {}
    out.update({k: model[k] for k in POLICY_MODEL_KEYS if k in model})
    return out


def main(args: list[str] | None = None) -> int:
    """The ``moedrive-lightning`` console script."""
    from lightning.pytorch.cli import LightningArgumentParser, LightningCLI

    class CLI(LightningCLI):
        """``--ckpt_path`` reads the checkpoint's hyperparameters as MoEDrivePolicy's arguments.

        Lightning's own reading passes them through unchanged (``--model.model.image_encoder.name`` ...), which
        MoEDrivePolicy's typed arguments refuse; the checkpoint is read weights-only, as Lightning does.
        """

        def _parse_ckpt_path(self) -> None:
            from pathlib import Path

            from moedrive.checkpoints import read_checkpoint

            subcommand = self.config.get("subcommand")
            ckpt_path = self.config[subcommand].get("ckpt_path") if subcommand else None
            if not ckpt_path or not Path(ckpt_path).is_file():
                return
            checkpoint = read_checkpoint(ckpt_path)
            hparams = policy_arguments(dict(checkpoint.get("hyper_parameters") or {}))
            if hparams:
                self.config = self.parser.parse_object({subcommand: {"model": hparams}}, self.config)

    from moedrive.cli.logs import quiet_library_warnings

    class ArgumentParser(LightningArgumentParser):
        """Dumps (``--print_config``, the saved ``config.yaml``) with every part field's type and default."""

        def dump(self, *args: Any, **kwargs: Any) -> str:
            text = super().dump(*args, **kwargs)
            fmt = kwargs.get("format", "parser_mode")
            return annotate_parts(text, PART_NODES) if fmt in ("parser_mode", "yaml") else text

    quiet_library_warnings()
    CLI(
        MoEDrivePolicy,
        MoEDriveData,
        parser_class=ArgumentParser,
        args=args,
        save_config_kwargs={"overwrite": True},
        trainer_defaults={"accelerator": "cpu", "devices": 1},
        auto_configure_optimizers=False,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Pre-flight checks: a mistake on the command line ends in one line naming the key, before any model is built.

Each check raises :class:`UsageError` (exit status 2). They run twice: once in ``moedrive``'s own process on the
composed config (the first combination of a multirun), and again inside every job, so a sweep value that only
one job has is still caught before that job builds anything.
"""

from __future__ import annotations

import difflib
import math
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from moedrive.errors import UserError


class UsageError(UserError):
    """A command line that cannot run; the message is one line for the user (printed as ``moedrive: error:``)."""


EVAL_VERBS = ("validate", "test", "predict")


def _hint(value: str, options: list[str]) -> str:
    close = difflib.get_close_matches(value, options, n=1)
    return f" Did you mean {close[0]!r}?" if close else ""


def unquote(value: str) -> str:
    """A Hydra override value without its quotes (``'a=b'`` -> ``a=b``)."""
    if len(value) >= 2 and value[0] == value[-1] and value[0] in "'\"":
        return value[1:-1].replace("\\'", "'").replace("\\\\", "\\")
    return value


# -- before composition --------------------------------------------------------------------------------------
def check_command_line(verb: str, overrides: list[str], known_groups: list[str], multirun: bool) -> None:
    """What can be told from the command line alone: a needed ckpt_path, an existing file, known groups."""
    given = {o.partition("=")[0].lstrip("+~"): unquote(o.partition("=")[2]) for o in overrides if "=" in o}
    if verb in EVAL_VERBS and not given.get("ckpt_path"):
        raise UsageError(
            f"moedrive {verb} needs ckpt_path=<run dir>/checkpoints/last.ckpt (the checkpoint to evaluate)"
        )
    ckpt = given.get("ckpt_path")
    literal = ckpt and "${" not in ckpt and not (multirun and "," in ckpt)
    if literal and ckpt != "null" and not Path(ckpt).expanduser().is_file():
        raise UsageError(f"ckpt_path={ckpt}: no such file")
    for key in given:
        if "/" in key and not key.startswith("hydra") and key not in known_groups:
            raise UsageError(
                f"unknown config group {key!r}.{_hint(key, known_groups)} Groups: {', '.join(known_groups)}"
            )


# -- after composition ---------------------------------------------------------------------------------------
def _type_ok(value: Any, annotation: Any) -> bool | None:
    """Whether ``value`` fits a simple annotation; None when the annotation is too rich to judge."""
    if annotation is Any:
        return True
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        results = [_type_ok(value, arg) for arg in typing.get_args(annotation)]
        if any(r is True for r in results):
            return True
        return None if any(r is None for r in results) else False
    if origin is typing.Literal:
        return value in typing.get_args(annotation)
    if annotation is type(None):
        return value is None
    if annotation is bool:
        return isinstance(value, bool)
    if annotation is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if annotation is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    if annotation is str:
        return isinstance(value, str)
    if origin in (list, tuple) or annotation in (list, tuple):
        return isinstance(value, list | tuple)
    if origin is dict or annotation is dict:
        return isinstance(value, Mapping)
    return None


def _describe(annotation: Any) -> str:
    text = str(annotation).replace("typing.", "").replace("NoneType", "None")
    return text.replace("Optional[int]", "int or None").replace("Union[", "one of [")


def check_trainer(trainer: Mapping[str, Any]) -> None:
    """Every ``trainer.*`` key is a Trainer argument of a fitting type (Lightning only asserts, later)."""
    import inspect

    from lightning.pytorch import Trainer

    params = inspect.signature(Trainer.__init__).parameters
    hints = typing.get_type_hints(Trainer.__init__)
    for key, value in trainer.items():
        if key not in params:
            raise UsageError(f"trainer.{key}: not a Lightning Trainer argument.{_hint(key, list(params))}")
        if value is None or key not in hints:
            continue
        if _type_ok(value, hints[key]) is False:
            raise UsageError(f"trainer.{key}={value!r}: expected {_describe(hints[key])}")
    for key in ("max_epochs", "max_steps"):
        value = trainer.get(key)
        if isinstance(value, int) and value < -1:
            raise UsageError(f"trainer.{key}={value}: must be -1 (no limit) or >= 0")
    for key, value in trainer.items():  # a NaN / inf reaches Lightning as a float and is used as is
        if isinstance(value, float) and not math.isfinite(value):
            raise UsageError(f"trainer.{key}={value}: must be a finite number")
    clip = trainer.get("gradient_clip_val")
    if isinstance(clip, int | float) and not isinstance(clip, bool) and clip < 0:
        raise UsageError(f"trainer.gradient_clip_val={clip}: must be >= 0 (0 or null: no clipping)")
    if "devices" in trainer and not _devices_ok(trainer["devices"]):
        raise UsageError(
            f"trainer.devices={trainer['devices']!r}: expected a count > 0, -1 (all), 'auto', "
            f"or device indices such as [0, 1] or '0,1'"
        )
    num_nodes = trainer.get("num_nodes")
    if num_nodes is not None:
        _positive(num_nodes, "trainer.num_nodes", allow_none=False)
    for key in ("accumulate_grad_batches", "check_val_every_n_epoch"):
        _positive(trainer.get(key), f"trainer.{key}")
    for key in ("limit_train_batches", "limit_val_batches", "limit_test_batches", "limit_predict_batches"):
        value = trainer.get(key)  # Lightning: a batch count, or a fraction of the loader
        if value is None or isinstance(value, bool):
            continue
        if (isinstance(value, int) and value < 0) or (isinstance(value, float) and not 0.0 <= value <= 1.0):
            raise UsageError(f"trainer.{key}={value!r}: must be a batch count >= 0 or a fraction in [0, 1]")
    check_accelerator(trainer.get("accelerator"))


def _devices_ok(value: Any) -> bool:
    """Lightning's forms of ``devices``: an int > 0 or -1, "auto", "-1", "N", "0,1", or a list of indices."""
    if value is None or value == "auto":
        return True
    if isinstance(value, bool):
        return False
    if isinstance(value, int):
        return value > 0 or value == -1
    if isinstance(value, list | tuple):
        return bool(value) and all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in value)
    if isinstance(value, str):
        text = value.strip()
        if text == "-1":
            return True
        parts = [p.strip() for p in text.split(",")]
        if len(parts) > 1:  # "0,1" or "1," (indices)
            parts = [p for p in parts if p]
            return bool(parts) and all(p.isdigit() for p in parts)
        return text.isdigit() and int(text) > 0
    return False


def check_accelerator(accelerator: Any) -> None:
    """``trainer=gpu`` (``accelerator=gpu|cuda|mps``) on a machine without one: one line now, not Lightning's
    traceback once the model is built."""
    name = str(accelerator or "auto").lower()
    if name in ("gpu", "cuda"):
        import torch

        if not torch.cuda.is_available():
            raise UsageError(
                f"trainer.accelerator={accelerator}: no CUDA GPU is available here "
                f"(torch.cuda.is_available() is False); use trainer=cpu or trainer.accelerator=auto"
            )
    elif name == "mps":
        import torch

        if not torch.backends.mps.is_available():
            raise UsageError(
                f"trainer.accelerator={accelerator}: Apple MPS is not available here; use trainer=cpu"
            )


#: Seeds numpy (and so Lightning's seed_everything) accepts.
SEED_RANGE = (0, 2**32 - 1)


def check_seed(seed: Any) -> None:
    low, high = SEED_RANGE
    if isinstance(seed, bool) or not isinstance(seed, int) or not low <= seed <= high:
        raise UsageError(f"seed={seed!r}: must be an integer in [{low}, {high}]")


def _finite(value: Any, key: str, low: float, low_inclusive: bool) -> None:
    number_ok = isinstance(value, int | float) and not isinstance(value, bool)
    if not number_ok or not math.isfinite(value):
        raise UsageError(f"{key}={value!r}: must be a finite number")
    if value < low or (value == low and not low_inclusive):
        raise UsageError(f"{key}={value!r}: must be {'>=' if low_inclusive else '>'} {low:g}")


def check_optimizer(optimizer: Mapping[str, Any]) -> None:
    """The learning rate finite and > 0, weight decay finite and >= 0, the schedule's factor finite and > 0."""
    if "lr" in optimizer:
        _finite(optimizer["lr"], "optimizer.lr", 0.0, low_inclusive=False)
    if "weight_decay" in optimizer:
        _finite(optimizer["weight_decay"], "optimizer.weight_decay", 0.0, low_inclusive=True)
    if "lr_gamma" in optimizer:
        _finite(optimizer["lr_gamma"], "optimizer.lr_gamma", 0.0, low_inclusive=False)
    milestones = optimizer.get("lr_milestones")
    if milestones is not None:
        ok = isinstance(milestones, list | tuple) and all(
            isinstance(m, int) and not isinstance(m, bool) and m >= 0 for m in milestones
        )
        if not ok:
            raise UsageError(f"optimizer.lr_milestones={milestones!r}: must be a list of epochs >= 0")


def check_loss(loss: Mapping[str, Any]) -> None:
    """Every loss weight finite and >= 0 (a NaN weight turns every step's loss into NaN)."""
    for key, value in loss.items():
        if isinstance(value, float | int) and not isinstance(value, bool):
            _finite(value, f"loss.{key}", 0.0, low_inclusive=True)


def _positive(value: Any, key: str, allow_none: bool = True) -> None:
    if value is None and allow_none:
        return
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise UsageError(f"{key}={value!r}: must be a positive integer")


def check_data(data: DictConfig) -> None:
    """The dataset's own checks of its node (``check_node``, see :mod:`moedrive.data`), the loader's sizes,
    then the dataset's config and value checks."""
    check_dataset_node(data.dataset)
    _positive(data.get("batch_size"), "data.batch_size", allow_none=False)
    _positive(data.get("eval_batch_size"), "data.eval_batch_size")
    check_dataset_values(OmegaConf.to_container(data.dataset, resolve=True))


def _node_values(node: DictConfig) -> dict[str, Any]:
    """The node's values, resolved, with a missing one (``???``, or an interpolation of one) as ``"???"``."""
    from omegaconf.errors import OmegaConfBaseException

    values: dict[str, Any] = {}
    for key in list(node.keys()):  # noqa: SIM118 - `in`/iteration on the node skip a missing value
        try:
            value = "???" if OmegaConf.is_missing(node, key) else node[key]
        except OmegaConfBaseException:  # e.g. val_clips: ${data.dataset.root}/... with root missing
            value = "???"
        is_container = OmegaConf.is_config(value)
        values[str(key)] = OmegaConf.to_container(value, resolve=True) if is_container else value
    return values


def check_dataset_node(dataset: DictConfig) -> None:
    """The named dataset's ``check_node`` on the composed node, if its config class has one (an unknown name is
    left to :func:`check_dataset_values`)."""
    from moedrive.registry import DATASETS

    name = dataset.get("name")
    if name is None or name not in DATASETS:
        return
    check = getattr(DATASETS.get(str(name)).config_cls, "check_node", None)
    if callable(check):
        try:
            check(_node_values(dataset), str(name))
        except (TypeError, ValueError) as exc:
            raise UsageError(str(exc)) from exc


def check_dataset_values(dataset: Mapping[str, Any]) -> None:
    """The dataset's own value checks (its config dataclass's ``validate()``), before any sample is made."""
    from moedrive.registry import DATASETS, RegistryError

    if "name" not in dataset:
        return
    try:
        _, config = DATASETS.config_from(dataset)
    except RegistryError as exc:
        raise UsageError(f"data.dataset: {exc}") from exc
    except (TypeError, ValueError) as exc:  # the dataclass's own __post_init__ checks
        raise UsageError(str(exc)) from exc
    validate = getattr(config, "validate", None)
    if callable(validate):
        try:
            validate()
        except (TypeError, ValueError) as exc:
            raise UsageError(str(exc)) from exc


def check_model(cfg: DictConfig) -> None:
    """The parts' own value checks (tau range, waypoint count, image size vs backbone)."""
    from moedrive.models.policy import validate_model_config

    model = OmegaConf.to_container(cfg.model, resolve=True)
    image_size = OmegaConf.select(cfg, "data.dataset.image_size")
    try:
        validate_model_config(model, image_size=None if image_size is None else list(image_size))
    except (ValueError, TypeError) as exc:
        raise UsageError(str(exc)) from exc


def check_config(cfg: DictConfig) -> None:
    """All checks on a composed config, cheapest first."""
    if "seed" in cfg:
        check_seed(cfg.seed)
    check_data(cfg.data)
    if "optimizer" in cfg:
        check_optimizer(OmegaConf.to_container(cfg.optimizer, resolve=True))
    if "loss" in cfg:
        check_loss(OmegaConf.to_container(cfg.loss, resolve=True))
    check_trainer(OmegaConf.to_container(cfg.trainer, resolve=True))
    check_model(cfg)


# -- user config files ---------------------------------------------------------------------------------------
#: YAML tags that would construct Python objects (or run code) in an unsafe loader; configs are plain data.
PYTHON_TAG_PREFIX = "tag:yaml.org,2002:python/"
_MAX_SCANNED_FILES = 2000


def yaml_error_line(exc: BaseException, path: str | Path | None = None) -> str:
    """A YAML parser's or constructor's error as one line naming the file, line and the refused tag."""
    mark = getattr(exc, "problem_mark", None) or getattr(exc, "context_mark", None)
    where = str(path) if path is not None else (getattr(mark, "name", None) or "config")
    line = f" line {mark.line + 1}" if mark is not None else ""
    problem = " ".join(str(getattr(exc, "problem", None) or exc).split())
    if PYTHON_TAG_PREFIX in problem or "!!python/" in problem:
        tag = problem.split("'")[1] if problem.count("'") >= 2 else problem
        return (
            f"{where}{line}: YAML tag {tag!r} refused (configs are plain data; a Python tag could run code)"
        )
    return f"{where}{line}: not valid YAML ({problem})"


def check_yaml_file(path: str | Path) -> None:
    """Refuse a YAML file with a Python tag (``!!python/object...``) or a syntax error, without constructing it."""
    import yaml

    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise UsageError(f"{path}: cannot read this config file ({exc})") from exc
    try:
        documents = list(yaml.compose_all(text, Loader=yaml.SafeLoader))  # nodes only: nothing is built
    except yaml.YAMLError as exc:
        raise UsageError(yaml_error_line(exc, path)) from exc
    stack = [d for d in documents if d is not None]
    while stack:
        node = stack.pop()
        tag = str(getattr(node, "tag", ""))
        if tag.startswith(PYTHON_TAG_PREFIX):
            line = node.start_mark.line + 1
            raise UsageError(
                f"{path} line {line}: YAML tag {tag!r} refused (configs are plain data; a Python tag could run code)"
            )
        if isinstance(node, yaml.MappingNode):
            stack.extend(item for pair in node.value for item in pair)
        elif isinstance(node, yaml.SequenceNode):
            stack.extend(node.value)


def check_config_sources(flags: list[str]) -> None:
    """The YAML files a user's ``--config-dir`` / ``--config-path`` (``-cd`` / ``-cp``) adds, checked before
    Hydra reads them (:func:`check_yaml_file`)."""
    folders: list[str] = []
    for i, flag in enumerate(flags):
        name, eq, inline = flag.partition("=")
        if name in ("--config-dir", "-cd", "--config-path", "-cp"):
            value = inline if eq else (flags[i + 1] if i + 1 < len(flags) else "")
            if value and not value.startswith("pkg://"):
                folders.append(value.removeprefix("file://"))
    scanned = 0
    for folder in folders:
        root = Path(folder).expanduser()
        if not root.is_dir():
            continue
        for path in sorted(root.rglob("*.yaml")) + sorted(root.rglob("*.yml")):
            scanned += 1
            if scanned > _MAX_SCANNED_FILES:
                return
            if path.is_file():
                check_yaml_file(path)

"""Pre-flight checks: a mistake on the command line ends in one line naming the key, before any model is built.

Each check raises :class:`UsageError` (exit status 2). They run twice: once in ``moedrive``'s own process on the
composed config (the first combination of a multirun), and again inside every job, so a sweep value that only
one job has is still caught before that job builds anything.
"""

from __future__ import annotations

import difflib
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


def _positive(value: Any, key: str, allow_none: bool = True) -> None:
    if value is None and allow_none:
        return
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise UsageError(f"{key}={value!r}: must be a positive integer")


def check_data(data: DictConfig) -> None:
    dataset = data.dataset
    name = dataset.get("name")
    if "root" in list(dataset.keys()):  # `in` on the node is False for a missing (???) value
        if OmegaConf.is_missing(dataset, "root") or str(dataset.root) in ("???", "", "None"):
            raise UsageError(
                f"data.dataset.root is not set: pass data.dataset.root=/path/to/Bench2Drive-base "
                f"(or set BENCH2DRIVE_ROOT) for data={name}"
            )
        root = Path(str(dataset.root)).expanduser()
        if not root.is_dir():
            raise UsageError(f"data.dataset.root={dataset.root}: no such folder")
    _positive(data.get("batch_size"), "data.batch_size", allow_none=False)
    _positive(data.get("eval_batch_size"), "data.eval_batch_size")
    _positive(dataset.get("max_samples"), "data.dataset.max_samples")
    counts = dataset.get("num_samples")
    if isinstance(counts, Mapping):
        for split, value in counts.items():
            _positive(value, f"data.dataset.num_samples.{split}", allow_none=False)


def check_model(cfg: DictConfig) -> None:
    """The parts' own value checks (tau range, waypoint count, image size vs backbone), if they offer them."""
    try:
        from moedrive.models.policy import validate_model_config
    except ImportError:  # pragma: no cover - parts without a validator
        return
    model = OmegaConf.to_container(cfg.model, resolve=True)
    image_size = OmegaConf.select(cfg, "data.dataset.image_size")
    try:
        validate_model_config(model, image_size=None if image_size is None else list(image_size))
    except (ValueError, TypeError) as exc:
        raise UsageError(str(exc)) from exc


def check_config(cfg: DictConfig) -> None:
    """All checks on a composed config, cheapest first."""
    check_data(cfg.data)
    check_trainer(OmegaConf.to_container(cfg.trainer, resolve=True))
    check_model(cfg)

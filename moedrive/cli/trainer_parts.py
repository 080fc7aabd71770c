"""Loggers and callbacks of a run, built from the ``logger`` and ``callbacks`` config groups.

Each group is a mapping of named nodes with a ``_target_`` (as in lightning-hydra-template), so a user adds one
with ``+callbacks.my_cb._target_=my_package.MyCallback`` and drops one with ``~callbacks.lr_monitor``. A node
whose value is null is skipped. A logger whose optional package is missing fails with the one ``pip install``
line that adds it, instead of an import traceback from deep inside Lightning.
"""

from __future__ import annotations

import importlib.util
import logging
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from moedrive.errors import UserError

log = logging.getLogger("moedrive")

# logger class name -> (modules of which one must be importable, the moedrive extra that installs one)
LOGGER_EXTRAS: dict[str, tuple[tuple[str, ...], str]] = {
    "TensorBoardLogger": (("tensorboard", "tensorboardX"), "tensorboard"),
    "WandbLogger": (("wandb",), "wandb"),
    "MLFlowLogger": (("mlflow",), "mlflow"),
    "CometLogger": (("comet_ml",), "comet"),
    "NeptuneLogger": (("neptune",), "neptune"),
}


class MissingExtraError(UserError):
    """A configured logger needs a package that is not installed; the message says which extra to install."""


class TrainerPartError(UserError):
    """A ``logger``/``callbacks`` node is malformed; the message names the node."""


def _nodes(group: Any, kind: str) -> dict[str, dict[str, Any]]:
    """The named nodes of a ``logger``/``callbacks`` group as plain dicts, in config order, nulls dropped."""
    if group is None or group is False:
        return {}
    if isinstance(group, DictConfig):
        group = OmegaConf.to_container(group, resolve=True)
    if not isinstance(group, Mapping):
        raise TrainerPartError(f"{kind} must be a mapping of named nodes with a _target_ each; got {group!r}")
    nodes: dict[str, dict[str, Any]] = {}
    for name, node in group.items():
        if node is None:
            continue
        if not isinstance(node, Mapping) or "_target_" not in node:
            raise TrainerPartError(
                f"{kind}.{name} needs a _target_ (a class or function path); got {node!r}. "
                f"Example: +{kind}.{name}._target_=my_package.MyClass"
            )
        nodes[str(name)] = dict(node)
    return nodes


def check_logger_extra(name: str, target: str) -> None:
    """Raise :class:`MissingExtraError` naming the extra when the logger's package is not importable."""
    requirement = LOGGER_EXTRAS.get(target.rsplit(".", 1)[-1])
    if requirement is None:
        return
    modules, extra = requirement
    if not any(importlib.util.find_spec(m) is not None for m in modules):
        raise MissingExtraError(
            f"logger.{name} ({target}) needs the package {modules[0]!r}, which is not installed: "
            f"pip install 'moedrive[{extra}]'"
        )


def _instantiate(kind: str, name: str, node: dict[str, Any]) -> Any:
    from hydra.errors import InstantiationException
    from hydra.utils import instantiate

    try:
        return instantiate(node, _convert_="all")
    except InstantiationException as exc:
        raise TrainerPartError(f"{kind}.{name}: {exc}") from exc


def build_loggers(cfg: DictConfig | Mapping[str, Any], run_dir: Path | str | None = None) -> list[Any]:
    """The Lightning loggers of ``cfg.logger`` (empty for ``logger=none``).

    ``run_dir`` is not needed by the shipped nodes (they name ``${hydra:runtime.output_dir}``) but fills a
    ``save_dir`` a node leaves out, so a user's own logger node lands in the run folder too.
    """
    loggers = []
    for name, node in _nodes(cfg.get("logger"), "logger").items():
        check_logger_extra(name, str(node["_target_"]))
        if run_dir is not None and "save_dir" not in node and _accepts(node["_target_"], "save_dir"):
            node["save_dir"] = str(run_dir)
        loggers.append(_instantiate("logger", name, node))
    return loggers


def _accepts(target: str, argument: str) -> bool:
    import inspect

    from hydra.utils import get_object

    try:
        return argument in inspect.signature(get_object(target)).parameters
    except (ImportError, AttributeError, TypeError, ValueError):
        return False


def build_callbacks(cfg: DictConfig | Mapping[str, Any], run_dir: Path | str | None = None) -> list[Any]:
    """The Lightning callbacks of ``cfg.callbacks``; a node's factory may return one callback, a list, or None.

    The learning-rate monitor is dropped when the run has no logger (Lightning refuses it then).
    """
    trainer = cfg.get("trainer") or {}
    has_logger = bool(_nodes(cfg.get("logger"), "logger")) and trainer.get("logger", True) is not False
    callbacks: list[Any] = []
    for name, node in _nodes(cfg.get("callbacks"), "callbacks").items():
        if not has_logger and str(node["_target_"]).endswith("LearningRateMonitor"):
            log.debug("callbacks.%s skipped: no logger to write the learning rate to", name)
            continue
        built = _instantiate("callbacks", name, node)
        if built is None:
            continue
        callbacks.extend(built if isinstance(built, list | tuple) else [built])
    return callbacks


# -- factories named by conf/callbacks/default.yaml -------------------------------------------------------------
def run_checkpoints(
    dirpath: str,
    monitor: str | None = "val/l2_avg",
    mode: str = "min",
    every_n_train_steps: int | None = None,
) -> list[Any]:
    """``best.ckpt`` (by ``monitor``) and ``last.ckpt`` in ``dirpath``; ``last.ckpt`` also every N steps.

    The step-wise ``last.ckpt`` makes a run resumable mid-epoch: the monitored metric only exists after
    validation, so the best/last pair alone saves at epoch ends.
    """
    from lightning.pytorch.callbacks import ModelCheckpoint

    checkpoints = [
        ModelCheckpoint(
            dirpath=dirpath,
            filename="best",
            monitor=monitor,
            mode=mode,
            save_last=True,
            save_top_k=1,
            auto_insert_metric_name=False,
            enable_version_counter=False,
        )
    ]
    if every_n_train_steps:
        checkpoints.append(
            ModelCheckpoint(
                dirpath=dirpath,
                filename="last",
                every_n_train_steps=int(every_n_train_steps),
                save_top_k=1,
                monitor=None,
                enable_version_counter=False,
            )
        )
    return checkpoints


def interactive() -> bool:
    """Whether stdout is a terminal a person watches (not a pipe, a file or a SLURM log)."""
    try:
        return sys.stdout.isatty()
    except (AttributeError, ValueError):
        return False


def progress_bar(enabled: bool = True, plain_refresh_rate: int = 50, rich: bool | None = None) -> Any:
    """Rich's progress bar on an interactive terminal, TQDM refreshed every ``plain_refresh_rate`` batches
    otherwise (a log file then gets a line per refresh, not one per batch); None when ``enabled`` is false."""
    if not enabled:
        return None
    use_rich = interactive() if rich is None else rich
    if use_rich and importlib.util.find_spec("rich") is not None:
        from lightning.pytorch.callbacks import RichProgressBar

        return RichProgressBar()
    from lightning.pytorch.callbacks import TQDMProgressBar

    return TQDMProgressBar(refresh_rate=1 if use_rich else max(1, int(plain_refresh_rate)))

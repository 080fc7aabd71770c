"""Which folder a run lives in, when it may resume there, and which config a checkpoint is evaluated with.

Three rules keep a study's runs apart and its numbers attributable:

* **Folders from overrides.** A single run lives in ``outputs/<command>/<experiment>_<dataset>`` plus, when the
  command line changes anything that can change results, those overrides (``geminus_synthetic,seed=1``). Each
  job of a multirun lives in ``<sweep dir>/experiment=<name>,<the overrides that differ between the jobs>``.
  A name longer than :data:`MAX_NAME` keeps a readable prefix and gets a short hash of the whole.
* **Resume only the same run.** ``fit`` resumes from ``checkpoints/last.ckpt`` only when the folder's saved
  ``config.yaml`` equals the new config, up to :data:`RESULT_NEUTRAL_KEYS` (keys that cannot change what is
  learned, e.g. ``trainer.max_epochs`` for a longer run). Otherwise it stops before any work, naming the keys.
* **A checkpoint carries its config.** ``fit`` stores the resolved config in every checkpoint
  (:data:`CHECKPOINT_KEY`); ``test|validate|predict|tau-sweep ckpt_path=X`` start from it, and command-line
  overrides apply on top.
"""

from __future__ import annotations

import copy
import hashlib
import os
import re
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from moedrive.errors import UserError

#: Keys (and key prefixes) whose value cannot change what a run learns or measures. They neither name a
#: folder nor block a resume. ``trainer.max_epochs``/``max_steps`` only say where training stops: a resumed
#: run with a larger value continues the same trajectory (the lr schedule's milestones are epochs).
RESULT_NEUTRAL_KEYS: tuple[str, ...] = (
    "command",
    "resume",
    "ckpt_path",
    "trainer.max_epochs",
    "trainer.max_steps",
    "trainer.enable_progress_bar",
    "trainer.enable_model_summary",
    "trainer.log_every_n_steps",
    "data.pin_memory",
    "checkpoint.every_n_train_steps",
    "logger",
    "callbacks",
    "plugins",
    "run_name",
)
#: Overrides that already appear in a single run's base name ``<experiment>_<dataset>``.
BASE_NAME_KEYS = ("experiment", "data")
MAX_NAME = 96
CHECKPOINT_KEY = "moedrive"
SWEEP_ID_ENV = "MOEDRIVE_SWEEP_ID"


class RunConfigError(UserError):
    """A run folder or checkpoint that cannot be used as asked; the message is one line for the user."""


def _matches(key: str, prefixes: Iterable[str]) -> bool:
    return any(key == p or key.startswith(p + ".") or key.startswith(p + "/") for p in prefixes)


def override_key(override: str) -> str:
    """``+model.router.tau=0.3`` -> ``model.router.tau``; ``model/router=x`` -> ``model/router``."""
    return override.partition("=")[0].lstrip("+~")


def is_sweep_value(value: str) -> bool:
    """Whether an override's value expands to several jobs under ``-m`` (Hydra's sweep syntax)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parsed = OverridesParser.create().parse_overrides([f"k={value}"])[0]
    return parsed.is_sweep_override()


def swept_keys(overrides: Iterable[str]) -> list[str]:
    """Keys of the command-line overrides that vary between the jobs of a multirun, in command-line order."""
    keys = []
    for override in overrides:
        key, sep, value = override.partition("=")
        if sep and not key.startswith("hydra") and is_sweep_value(value):
            keys.append(key.lstrip("+~"))
    return keys


def folder_name(*parts: str) -> str:
    """Join name parts into one safe folder name; a long one keeps a readable prefix and gets a hash."""
    name = ",".join(p for p in parts if p)
    name = re.sub(r"[/\\]", ".", name)  # model/router=lora -> model.router=lora, never a nested folder
    name = re.sub(r"[^A-Za-z0-9_.,=+\-@\[\]{}]", "_", name)
    if len(name) <= MAX_NAME:
        return name
    digest = hashlib.sha1(name.encode()).hexdigest()[:8]
    return f"{name[: MAX_NAME - 9].rstrip(',')}-{digest}"


def name_excluded_keys(overrides: list[str], multirun: bool) -> list[str]:
    """The command-line keys Hydra must leave out of ``override_dirname`` for this invocation.

    A single run is named by what can change results; a multirun job only by the swept keys (the experiment
    is always the first part of a job's name, so it is left out here).
    """
    keys = [override_key(o) for o in overrides if "=" in o and not o.startswith("hydra")]
    if multirun:
        swept = set(swept_keys(overrides))
        return sorted({k for k in keys if k not in swept} | {"experiment", "command"})
    return sorted({k for k in keys if k in BASE_NAME_KEYS or _matches(k, RESULT_NEUTRAL_KEYS)} | {"command"})


def register_resolvers() -> None:
    """``${moedrive_dirname:a,b}``: :func:`folder_name` of the parts, for ``hydra.run.dir`` / sweep subdirs."""
    if not OmegaConf.has_resolver("moedrive_dirname"):
        OmegaConf.register_new_resolver("moedrive_dirname", lambda *parts: folder_name(*map(str, parts)))


# -- resume -------------------------------------------------------------------------------------------------
def _flatten(node: Any, prefix: str = "") -> Iterator[tuple[str, Any]]:
    if isinstance(node, Mapping):
        for key, value in node.items():
            yield from _flatten(value, f"{prefix}.{key}" if prefix else str(key))
    else:
        yield prefix, node


def config_differences(
    old: Mapping[str, Any], new: Mapping[str, Any], ignore: Iterable[str] = RESULT_NEUTRAL_KEYS
) -> list[tuple[str, Any, Any]]:
    """``(key, old, new)`` for every leaf that differs, ignoring result-neutral keys; lists compare whole."""
    ignore = tuple(ignore)
    a, b = dict(_flatten(old)), dict(_flatten(new))
    missing = object()
    diffs = []
    for key in sorted(set(a) | set(b)):
        if _matches(key, ignore):
            continue
        x, y = a.get(key, missing), b.get(key, missing)
        if x != y:
            diffs.append((key, None if x is missing else x, None if y is missing else y))
    return diffs


def describe_differences(diffs: list[tuple[str, Any, Any]], limit: int = 4) -> str:
    diffs = sorted(diffs, key=lambda d: (not d[0].endswith("name"), d[0]))  # which part changed, first
    shown = ", ".join(f"{k}: {a!r} -> {b!r}" for k, a, b in diffs[:limit])
    more = f" (+{len(diffs) - limit} more)" if len(diffs) > limit else ""
    return shown + more


def plain(cfg: DictConfig | Mapping[str, Any]) -> dict[str, Any]:
    """The resolved config as plain containers, without the ``hydra`` node."""
    data = OmegaConf.to_container(cfg, resolve=True) if isinstance(cfg, DictConfig) else dict(cfg)
    data.pop("hydra", None)
    return data


def resume_decision(run_dir: Path, cfg: Mapping[str, Any], resume: bool) -> Path | None:
    """The checkpoint ``fit`` resumes from (``checkpoints/last.ckpt``; when it is missing or damaged,
    :func:`moedrive.training.crash_safety.resume_checkpoint` picks ``last-prev.ckpt`` or ``best.ckpt`` and says
    so), or None to start fresh: only when the folder holds no checkpoint at all or ``resume=false``. Raises when
    the folder holds another run."""
    checkpoints = run_dir / "checkpoints"
    last = checkpoints / "last.ckpt"
    saved_path = run_dir / "config.yaml"
    if not resume or not (last.exists() or (checkpoints.is_dir() and any(checkpoints.glob("*.ckpt")))):
        return None
    if not saved_path.exists():
        raise RunConfigError(
            f"{run_dir} has checkpoints but no config.yaml, so moedrive cannot tell whether it is the same run; "
            f"start fresh with resume=false or pick another folder (hydra.run.dir=... / hydra.sweep.dir=...)"
        )
    saved = OmegaConf.to_container(OmegaConf.load(saved_path), resolve=False)
    diffs = config_differences(saved, cfg)
    if diffs:
        raise RunConfigError(
            f"{run_dir} holds a run with another config ({describe_differences(diffs)}); "
            f"start fresh there with resume=false, or pick another folder (hydra.run.dir=... / hydra.sweep.dir=...)"
        )
    return last


# -- checkpoints carry their config --------------------------------------------------------------------------
#: Top-level sections a checkpoint's config decides unless the command line changes them.
CHECKPOINT_SECTIONS = ("model", "loss", "optimizer", "runtime", "seed", "experiment_name", "data")


def checkpoint_record(cfg: DictConfig, choices: Mapping[str, Any]) -> dict[str, Any]:
    """What ``fit`` stores in each checkpoint under :data:`CHECKPOINT_KEY` (plain types: weights-only loads)."""
    return {
        "config": {k: v for k, v in plain(cfg).items() if k in CHECKPOINT_SECTIONS},
        "choices": {str(k): (None if v is None else str(v)) for k, v in choices.items()},
    }


def config_callback(record: dict[str, Any]) -> Any:
    """A Lightning callback adding ``record`` to every checkpoint under :data:`CHECKPOINT_KEY`."""
    import lightning as L

    class ConfigInCheckpoint(L.Callback):
        def on_save_checkpoint(self, trainer: Any, pl_module: Any, checkpoint: dict[str, Any]) -> None:
            checkpoint[CHECKPOINT_KEY] = record

    return ConfigInCheckpoint()


def read_checkpoint_record(path: str | Path) -> dict[str, Any]:
    """The saved config of a checkpoint (empty for checkpoints written before moedrive stored it)."""
    from moedrive.inference import read_checkpoint

    try:
        checkpoint = read_checkpoint(path)
    except FileNotFoundError as exc:
        raise RunConfigError(f"ckpt_path={path}: no such file") from exc
    except UserError as exc:  # refused (pickled code) or unreadable: the reader's one line, with its remedy
        raise RunConfigError(f"ckpt_path={exc}") from exc
    record = checkpoint.get(CHECKPOINT_KEY) or {}
    if not record and "hyper_parameters" in checkpoint:  # older checkpoints: the module's own hparams
        record = {"config": dict(checkpoint["hyper_parameters"]), "choices": {}}
    return record


def checkpoint_run_name(record: Mapping[str, Any], ckpt_path: str | Path | None = None) -> str | None:
    """The evaluation's folder name: ``<experiment>_<dataset>`` of the run a checkpoint comes from, plus what
    names that run's own folder apart (``geminus_synthetic,seed=1`` for ``.../experiment=geminus,seed=1/
    checkpoints/last.ckpt`` or ``outputs/fit/geminus_synthetic,seed=1/checkpoints/...``), so that the
    evaluations of two runs never share a folder."""
    saved = record.get("config") or {}
    experiment = saved.get("experiment_name")
    dataset = ((saved.get("data") or {}).get("dataset") or {}).get("name")
    if not (experiment and dataset):
        return None
    base = f"{experiment}_{dataset}"
    path = Path(str(ckpt_path)).expanduser() if ckpt_path is not None else None
    if path is None or path.parent.name != "checkpoints":
        return base
    folder = path.parent.parent.name
    if folder == base or folder.startswith(base + ","):
        return folder
    rest = [p for p in folder.split(",") if p and p != f"experiment={experiment}"]
    return ",".join([base, *rest])


def apply_checkpoint_config(
    cfg: DictConfig, record: Mapping[str, Any], task_overrides: list[str], ckpt_path: str
) -> DictConfig:
    """The config to evaluate ``ckpt_path`` with: the checkpoint's sections, then the command line on top.

    A section the command line selects a group for (``data=synthetic``) comes from that group; dotted
    overrides (``model.router.tau=0.3``) apply to the checkpoint's values. A model group override that
    changes the architecture is a mismatch and raises, naming the keys.
    """
    saved = record.get("config") or {}
    keys = [override_key(o) for o in task_overrides if "=" in o]
    out = copy.deepcopy(cfg)
    OmegaConf.set_struct(out, False)
    for section in CHECKPOINT_SECTIONS:
        if section not in saved:
            continue
        group_selected = any(k == section or k.startswith(section + "/") for k in keys)
        if section == "model":  # an experiment selects model groups
            group_selected = group_selected or "experiment" in keys
        if section == "model" and group_selected:
            diffs = config_differences(
                saved["model"], OmegaConf.to_container(cfg.model, resolve=True), ignore=()
            )
            dotted = {k for k in keys if k.startswith("model.")}
            diffs = [d for d in diffs if f"model.{d[0]}" not in dotted]
            if diffs:
                raise RunConfigError(
                    f"ckpt_path={ckpt_path} was trained with another model than the command line asks for "
                    f"({describe_differences([(f'model.{k}', a, b) for k, a, b in diffs])}); drop the model "
                    f"group override, or change only inference settings such as model.router.tau"
                )
        if group_selected and section != "model":
            continue
        if section == "experiment_name" and "experiment" in keys:
            continue
        out[section] = saved[section]
    # dotted command-line overrides win over the checkpoint's values
    for override in task_overrides:
        key, sep, value = override.lstrip("+~").partition("=")
        if sep and "/" not in key and key.split(".")[0] in saved and "." in key:
            from hydra.core.override_parser.overrides_parser import OverridesParser

            parsed = OverridesParser.create().parse_overrides([f"{key}={value}"])[0]
            OmegaConf.update(out, key, parsed.value(), force_add=True)
    return out


def job_identity() -> dict[str, Any]:
    """Which sweep (if any) this job belongs to, and its own command-line overrides: the ablation table's keys."""
    from hydra.core.hydra_config import HydraConfig

    overrides = {}
    for override in HydraConfig.get().overrides.task:
        key = override_key(override)
        if not key.startswith(("hydra", "command")):
            overrides[key] = override.partition("=")[2]
    return {"sweep_id": os.environ.get(SWEEP_ID_ENV), "overrides": overrides}

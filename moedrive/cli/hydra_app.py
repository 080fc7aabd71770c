"""Lightning's verbs (fit / validate / test / predict) as a Hydra application.

``moedrive fit experiment=geminus data=synthetic`` composes ``conf/`` (shipped in the package as
``moedrive.conf``), builds the LightningModule and DataModule, and runs the verb in the run folder, which holds
the resolved ``config.yaml``, ``checkpoints/{last,best}.ckpt`` and ``metrics.json``.
"""

from __future__ import annotations

import difflib
import json
import logging
import sys
from importlib import resources
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from moedrive.registry import ENCODERS, EXPERTS, ROUTERS, Registry, load_plugins

log = logging.getLogger("moedrive")

VERBS = ("fit", "validate", "test", "predict")
CONFIG_PACKAGE = "moedrive.conf"

# Hydra group -> (registry, base class the part must subclass, or None)
PART_GROUPS: dict[str, tuple[Registry[Any], str | None]] = {
    "model/image_encoder": (ENCODERS, "ImageEncoder"),
    "model/measurement_encoder": (ENCODERS, "MeasurementEncoder"),
    "model/router": (ROUTERS, None),
    "model/experts": (EXPERTS, None),
}


class ConfigSelectionError(ValueError):
    pass


def config_dir() -> Path:
    return Path(str(resources.files(CONFIG_PACKAGE)))


def _group_parts(group: str) -> dict[str, dict[str, Any]]:
    """Registered parts selectable in a Hydra group, with their default config nodes."""
    from moedrive.models import encoders

    registry, base_name = PART_GROUPS[group]
    base = getattr(encoders, base_name) if base_name else None
    return {
        entry.name: entry.default_config()
        for entry in registry.entries()
        if base is None or issubclass(entry.cls, base)
    }


def register_parts_with_hydra() -> None:
    """Make every registered part (plugins included) selectable as ``model/<group>=<name>``, typed.

    Each part's config dataclass becomes the structured schema of its node (moedrive.cli.schema): the option
    itself when no YAML of the same name exists (a YAML of the same name would be "schema-matched" by Hydra,
    a deprecated path), and ``schema/<kind>/<name>`` for YAML presets to extend. Plugin datasets become
    ``data=<name>``; ``schema/loss`` and ``schema/optimizer`` type the loss weights and the optimiser.
    """
    from hydra.core.config_store import ConfigStore

    from moedrive.cli.schema import store_datasets, store_part, store_training_schemas

    load_plugins()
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


def _write_json(path: Path, data: dict[str, Any]) -> None:
    path.write_text(json.dumps(data, indent=2, sort_keys=False) + "\n")


def run_verb(cfg: DictConfig) -> dict[str, Any] | None:
    """Build everything from a composed config and run ``cfg.command``; returns the metrics written."""
    import lightning as L
    from hydra.core.hydra_config import HydraConfig

    from moedrive.cli.logs import route_library_logs
    from moedrive.cli.trainer_parts import build_callbacks, build_loggers
    from moedrive.evaluation.tables import write_tables
    from moedrive.training.datamodule import DrivingDataModule
    from moedrive.training.module import MoEDriveModule

    verb = str(cfg.command)
    if verb not in VERBS:
        raise ConfigSelectionError(f"command={verb!r}; use one of {VERBS}")
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    route_library_logs()  # each Lightning log line once (Hydra's console + moedrive.log), see moedrive.cli.logs
    run_dir.mkdir(parents=True, exist_ok=True)
    L.seed_everything(int(cfg.seed), workers=True, verbose=False)

    module = MoEDriveModule(
        model=cfg.model, loss=cfg.loss, optimizer=cfg.optimizer, runtime=cfg.get("runtime")
    )
    datamodule = DrivingDataModule(**OmegaConf.to_container(cfg.data, resolve=True))
    callbacks: list[Any] = build_callbacks(cfg, run_dir)  # conf/callbacks/, +callbacks.<name>=...
    trainer_cfg = OmegaConf.to_container(cfg.trainer, resolve=True)
    loggers = build_loggers(cfg, run_dir) if trainer_cfg.pop("logger", True) is not False else []
    trainer = L.Trainer(
        **{k: v for k, v in trainer_cfg.items() if v is not None},
        default_root_dir=str(run_dir),
        callbacks=callbacks,
        logger=loggers or False,  # conf/logger/: csv (default), tensorboard, wandb, mlflow, many, none
    )
    if trainer.is_global_zero:
        (run_dir / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))

    ckpt_path = cfg.ckpt_path
    if verb == "fit":
        last = run_dir / "checkpoints" / "last.ckpt"
        if ckpt_path is None and cfg.resume and last.exists():
            log.info("resuming from %s", last)
            ckpt_path = str(last)
        trainer.fit(module, datamodule=datamodule, ckpt_path=ckpt_path, weights_only=True)
        if "val" not in module.last_metrics:  # a resumed run that had already finished: measure again
            trainer.validate(module, datamodule=datamodule, verbose=False)
        metrics = module.last_metrics["val"]
    elif verb in ("validate", "test"):
        if ckpt_path is None:
            raise ConfigSelectionError(f"moedrive {verb} needs ckpt_path=<run dir>/checkpoints/last.ckpt")
        run = trainer.validate if verb == "validate" else trainer.test
        run(module, datamodule=datamodule, ckpt_path=ckpt_path, weights_only=True, verbose=False)
        metrics = module.last_metrics["val" if verb == "validate" else "test"]
    else:
        if ckpt_path is None:
            raise ConfigSelectionError("moedrive predict needs ckpt_path=<run dir>/checkpoints/last.ckpt")
        predictions = trainer.predict(module, datamodule=datamodule, ckpt_path=ckpt_path, weights_only=True)
        metrics = (
            _save_predictions(run_dir, predictions or [], module.expert_names)
            if trainer.is_global_zero
            else None
        )

    if trainer.is_global_zero and metrics is not None:
        metrics = {**metrics, "experiment": str(cfg.experiment_name), "run_dir": str(run_dir)}
        _write_json(run_dir / "metrics.json", metrics)
        if verb != "predict":
            write_tables(metrics, run_dir / "tables.md")
        print(f"[moedrive] {verb} done. Run folder: {run_dir}")
        print(f"[moedrive] metrics: {run_dir / 'metrics.json'} (l2_avg={metrics.get('l2_avg')})")
    return metrics


def _save_predictions(
    run_dir: Path, predictions: list[dict[str, Any]], expert_names: list[str]
) -> dict[str, Any]:
    import numpy as np
    import torch

    arrays = (
        {key: torch.cat([p[key] for p in predictions]).cpu().numpy() for key in predictions[0]}
        if predictions
        else {}
    )
    np.savez(run_dir / "predictions.npz", expert_names=np.array(expert_names), **arrays)
    counts = (
        np.bincount(arrays["assignment"], minlength=len(expert_names))
        if arrays
        else np.zeros(len(expert_names))
    )
    total = max(int(counts.sum()), 1)
    return {
        "num_samples": int(counts.sum()),
        "expert_utilization": {n: float(c) / total for n, c in zip(expert_names, counts)},
        "predictions": str(run_dir / "predictions.npz"),
    }


_FLAGS_WITH_VALUE = {
    "--cfg",
    "-c",
    "--package",
    "-p",
    "--info",
    "-i",
    "--config-path",
    "-cp",
    "--config-name",
    "-cn",
}
_FLAGS_WITH_VALUE |= {"--config-dir", "-cd", "--experimental-rerun", "--shell-completion", "-sc"}


def split_hydra_flags(args: list[str]) -> tuple[list[str], list[str]]:
    """Hydra's own flags (``-m``, ``--cfg job`` ...) apart from ``key=value`` overrides, order kept."""
    flags, positional = [], []
    i = 0
    while i < len(args):
        arg = args[i]
        if arg.startswith("-"):
            flags.append(arg)
            takes_value = arg in _FLAGS_WITH_VALUE and i + 1 < len(args) and not args[i + 1].startswith("-")
            if takes_value and (arg not in ("--info", "-i") or "=" not in args[i + 1]):
                flags.append(args[i + 1])
                i += 1
        else:
            positional.append(arg)
        i += 1
    return flags, positional


def main(verb: str, overrides: list[str]) -> int:
    """Run a Lightning verb through Hydra with command-line overrides (``-m`` for multirun)."""
    import hydra

    register_parts_with_hydra()
    check_group_overrides(split_hydra_flags(overrides)[1])

    @hydra.main(config_path=f"pkg://{CONFIG_PACKAGE}", config_name="config", version_base="1.3")
    def _app(cfg: DictConfig) -> None:
        run_verb(cfg)

    flags, positional = split_hydra_flags(overrides)
    sys.argv = [sys.argv[0], *flags, f"command={verb}", *positional]
    try:
        _app()
    except SystemExit as exc:  # Hydra exits on its own errors; pass the code through
        return int(exc.code or 0)
    return 0

"""Running a composed config: the job Hydra starts for ``moedrive fit|validate|test|predict``.

:func:`run_verb` owns the run folder (lock, attempt record; moedrive.run_folder), checks the config once more with
what only the job knows (the checkpoint's own config for an evaluation, fit's resume decision), builds the
LightningModule, the DataModule and the Trainer, runs the verb and writes ``metrics.json`` (``metrics-<verb>.json``
beside a fit), its tables and, for ``predict``, ``predictions.npz``.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from moedrive.cli import EVAL_VERBS, VERBS
from moedrive.cli.composition import HYDRA_SUBDIR_ENV
from moedrive.cli.config_groups import ConfigSelectionError

log = logging.getLogger("moedrive")


def prepare_run(cfg: DictConfig, verb: str, run_dir: Path) -> tuple[DictConfig, Path | None]:
    """Checks, the checkpoint's own config for evaluations, and fit's resume decision -- before any work."""
    from hydra.core.hydra_config import HydraConfig

    from moedrive.cli.checks import check_config
    from moedrive.cli.run_config import (
        apply_checkpoint_config,
        plain,
        read_checkpoint_record,
        resume_decision,
    )

    task = list(HydraConfig.get().overrides.task)
    if verb in EVAL_VERBS:
        if cfg.ckpt_path is None:
            raise ConfigSelectionError(f"moedrive {verb} needs ckpt_path=<run dir>/checkpoints/last.ckpt")
        if not Path(str(cfg.ckpt_path)).expanduser().is_file():
            raise ConfigSelectionError(f"ckpt_path={cfg.ckpt_path}: no such file")
        user = [o for o in task if not o.startswith(("run_name=", "++command="))]
        cfg = apply_checkpoint_config(cfg, read_checkpoint_record(cfg.ckpt_path), user, str(cfg.ckpt_path))
    resume_from = None
    if verb == "fit":
        resume_from = resume_decision(run_dir, plain(cfg), bool(cfg.resume))
    with weights_from_checkpoint(verb, cfg, resume_from):
        check_config(cfg)
    return cfg, resume_from


def save_hydra_files(cfg: DictConfig, run_dir: Path) -> None:
    """Write what Hydra would have written to ``<run>/.hydra/`` (the composed config, Hydra's node, the task
    overrides), atomically, from the rank-0 process only (see :func:`hydra_subdir_overrides`)."""
    from hydra.core.hydra_config import HydraConfig

    from moedrive.run_folder import process_rank
    from moedrive.runs import atomic_write_text

    subdir = os.environ.get(HYDRA_SUBDIR_ENV)
    if not subdir or process_rank() != 0 or HydraConfig.get().output_subdir is not None:
        return
    hydra_cfg = HydraConfig.instance().cfg
    hydra_node = OmegaConf.create(OmegaConf.to_container(hydra_cfg, resolve=False))
    with contextlib.suppress(Exception):  # the record says where the files are, as Hydra's own would
        hydra_node.hydra.output_subdir = subdir
    folder = run_dir / subdir
    atomic_write_text(folder / "config.yaml", OmegaConf.to_yaml(cfg))
    atomic_write_text(folder / "hydra.yaml", OmegaConf.to_yaml(hydra_node))
    atomic_write_text(folder / "overrides.yaml", OmegaConf.to_yaml(HydraConfig.get().overrides.task))


def weights_from_checkpoint(verb: str, cfg: DictConfig, resume_from: Path | None) -> Any:
    """A context in which image encoders skip ImageNet weights, when a checkpoint is about to supply every weight.

    Evaluations and resumed fits must not need the pretrained file (or network) the run started from.
    """
    from moedrive.models.encoders import pretrained_weights_disabled

    from_checkpoint = verb in EVAL_VERBS or resume_from is not None or cfg.get("ckpt_path") is not None
    return pretrained_weights_disabled() if from_checkpoint else contextlib.nullcontext()


def resolve_runtime(runtime: Any, accelerator: Any) -> dict[str, Any]:
    """``runtime`` with ``null`` (auto) switches decided: bf16 autocast and channels-last on when training on CUDA.

    Both are tested to match eager fp32 (docs/performance.md); on CPU they stay off (bf16 is slower there).
    """
    options = dict(
        OmegaConf.to_container(runtime, resolve=True) if isinstance(runtime, DictConfig) else runtime or {}
    )
    auto = [k for k in ("channels_last", "bf16") if k in options and options[k] is None]
    if auto:
        import torch

        cuda = str(accelerator or "cpu") in ("gpu", "cuda", "auto") and torch.cuda.is_available()
        options.update({k: cuda for k in auto})
    return options


def run_verb(cfg: DictConfig) -> dict[str, Any] | None:
    """Run ``cfg.command`` owning its run folder (lock, attempt record; moedrive.run_folder); returns the metrics.

    A :class:`moedrive.runs.RunError` (divergence, preemption, a damaged checkpoint, a locked folder) ends the
    run with one ``moedrive: error:`` line and its exit status (1; 128+signal for a preemption). In a
    multirun a diverged job fails alone (the sweep goes on); a preemption stops the whole process.
    """
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    from moedrive.run_folder import run_guard
    from moedrive.runs import RunError

    run_dir = Path(HydraConfig.get().runtime.output_dir)
    try:
        with run_guard(run_dir, str(cfg.command)):
            return _run_verb_in_folder(cfg)
    except RunError as exc:
        print(f"moedrive: error: {exc}", file=sys.stderr, flush=True)
        if HydraConfig.get().mode == RunMode.MULTIRUN and exc.exit_code == 1:
            raise
        raise SystemExit(exc.exit_code) from None


def _run_verb_in_folder(cfg: DictConfig) -> dict[str, Any] | None:
    """Build everything from a composed config and run ``cfg.command``; returns the metrics written."""
    import lightning as L
    from hydra.core.hydra_config import HydraConfig

    from moedrive.cli.logs import route_library_logs

    verb = str(cfg.command)
    if verb not in VERBS:
        raise ConfigSelectionError(f"command={verb!r}; use one of {VERBS}")
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    route_library_logs()  # each Lightning log line once (Hydra's console + moedrive.log), see moedrive.cli.logs
    composed = cfg
    cfg, resume_from = prepare_run(cfg, verb, run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    save_hydra_files(composed, run_dir)  # only now: a refused command leaves the folder's .hydra/ as it was
    L.seed_everything(int(cfg.seed), workers=True, verbose=False)

    module, datamodule, trainer = _build(cfg, verb, run_dir, resume_from)
    if trainer.is_global_zero:
        _write_resolved_config(cfg, verb, run_dir)
    if verb == "fit":
        ckpt_path, done = _fit_start(cfg, run_dir, resume_from)
        if done is not None:
            return done
        trainer.fit(module, datamodule=datamodule, ckpt_path=ckpt_path, weights_only=True)
        if "val" not in module.last_metrics:  # a resumed run that had already finished: measure again
            trainer.validate(module, datamodule=datamodule, verbose=False)
        metrics = module.last_metrics["val"]
    elif verb in ("validate", "test"):
        metrics = _evaluate(verb, cfg.ckpt_path, module, datamodule, trainer)
    else:
        if cfg.ckpt_path is None:
            raise ConfigSelectionError("moedrive predict needs ckpt_path=<run dir>/checkpoints/last.ckpt")
        predictions = trainer.predict(
            module, datamodule=datamodule, ckpt_path=cfg.ckpt_path, weights_only=True
        )
        metrics = (
            _save_predictions(run_dir, predictions or [], module.expert_names)
            if trainer.is_global_zero
            else None
        )
    if trainer.is_global_zero and metrics is not None:
        metrics = _write_metrics(metrics, cfg, verb, run_dir)
    return metrics


def _build(cfg: DictConfig, verb: str, run_dir: Path, resume_from: Path | None) -> tuple[Any, Any, Any]:
    """The LightningModule, the DataModule and the Trainer (callbacks, loggers, atomic checkpoints) of ``cfg``."""
    import lightning as L
    from hydra.core.hydra_config import HydraConfig

    from moedrive.cli.run_config import checkpoint_record, config_callback
    from moedrive.cli.trainer_parts import build_callbacks, build_loggers
    from moedrive.training.crash_safety import AtomicCheckpointIO, crash_safety_callbacks
    from moedrive.training.datamodule import DrivingDataModule
    from moedrive.training.module import MoEDriveModule

    with weights_from_checkpoint(verb, cfg, resume_from):
        module = MoEDriveModule(
            model=cfg.model,
            loss=cfg.loss,
            optimizer=cfg.optimizer,
            runtime=resolve_runtime(cfg.get("runtime"), cfg.trainer.get("accelerator")),
        )
    datamodule = DrivingDataModule(**OmegaConf.to_container(cfg.data, resolve=True), seed=int(cfg.seed))
    callbacks: list[Any] = build_callbacks(cfg, run_dir)  # conf/callbacks/, +callbacks.<name>=...
    callbacks.append(config_callback(checkpoint_record(cfg, HydraConfig.get().runtime.choices)))
    if verb == "fit":  # RNG states in checkpoints, divergence guard, SIGTERM/SIGUSR1 -> last.ckpt
        callbacks += crash_safety_callbacks(run_dir / "checkpoints" / "last.ckpt")
    trainer_cfg = OmegaConf.to_container(cfg.trainer, resolve=True)
    loggers = build_loggers(cfg, run_dir) if trainer_cfg.pop("logger", True) is not False else []
    trainer = L.Trainer(
        **{k: v for k, v in trainer_cfg.items() if v is not None},
        default_root_dir=str(run_dir),
        callbacks=callbacks,
        logger=loggers or False,  # conf/logger/: csv (default), tensorboard, wandb, mlflow, many, none
        plugins=[AtomicCheckpointIO()],  # temp file + fsync + rename; last-prev.ckpt; no non-finite weights
    )
    return module, datamodule, trainer


def _write_resolved_config(cfg: DictConfig, verb: str, run_dir: Path) -> None:
    """``config.yaml``; an evaluation beside a fit's checkpoints keeps the fit's (its resume rule reads it)."""
    from moedrive.run_folder import metrics_path
    from moedrive.runs import atomic_write_text

    config_name = (
        "config.yaml"
        if verb == "fit" or metrics_path(run_dir, verb).name == "metrics.json"
        else (f"config-{verb}.yaml")
    )
    atomic_write_text(run_dir / config_name, OmegaConf.to_yaml(cfg, resolve=True))


def _fit_start(
    cfg: DictConfig, run_dir: Path, resume_from: Path | None
) -> tuple[str | None, dict[str, Any] | None]:
    """The checkpoint fit starts from, or (a re-run of a finished fit) the metrics it already wrote."""
    from moedrive.cli.callbacks import finished_fit
    from moedrive.run_folder import note_attempt
    from moedrive.training.crash_safety import inspect_checkpoint, resume_checkpoint

    ckpt_path = cfg.ckpt_path
    if ckpt_path is None and resume_from is not None:  # last.ckpt, else the newest intact one
        chosen = resume_checkpoint(run_dir / "checkpoints", resume_from)
        # a re-run of a finished fit (e.g. only logger= changed): one line, not a resume into 0 steps
        if chosen is not None and (done := finished_fit(run_dir, chosen.global_step, cfg)) is not None:
            return None, done
        if chosen is not None:
            log.info("resuming from %s", chosen.path)
            print(f"[moedrive] resuming from {chosen.path} (step {chosen.global_step})", flush=True)
            ckpt_path = str(chosen.path)
            note_attempt(resumed_from=ckpt_path, resumed_step=chosen.global_step)
    elif ckpt_path is not None:
        inspect_checkpoint(ckpt_path, for_resume=True)
    return ckpt_path, None


def _evaluate(verb: str, ckpt_path: Any, module: Any, datamodule: Any, trainer: Any) -> dict[str, Any]:
    """``validate`` / ``test`` of a checkpoint: its metrics, with the checkpoint's path, step and epoch."""
    from moedrive.training.crash_safety import inspect_checkpoint

    if ckpt_path is None:
        raise ConfigSelectionError(f"moedrive {verb} needs ckpt_path=<run dir>/checkpoints/last.ckpt")
    measured = inspect_checkpoint(ckpt_path)
    run = trainer.validate if verb == "validate" else trainer.test
    run(module, datamodule=datamodule, ckpt_path=ckpt_path, weights_only=True, verbose=False)
    metrics = module.last_metrics["val" if verb == "validate" else "test"]
    metrics = {**metrics, "ckpt_path": str(measured.path), "ckpt_global_step": measured.global_step}
    metrics["ckpt_epoch"] = measured.epoch
    return metrics


def _write_metrics(metrics: dict[str, Any], cfg: DictConfig, verb: str, run_dir: Path) -> dict[str, Any]:
    """``metrics.json`` (``metrics-<verb>.json`` beside a fit's) with the run's identity, and its tables."""
    from moedrive.cli.run_config import job_identity
    from moedrive.evaluation.tables import write_tables
    from moedrive.run_folder import metrics_path
    from moedrive.runs import write_json

    metrics = {**metrics, "experiment": str(cfg.experiment_name), "run_dir": str(run_dir)}
    metrics.update(job_identity())
    metrics["command"] = verb
    out = metrics_path(run_dir, verb)  # validate/test/predict never overwrite a fit's metrics.json
    write_json(out, metrics)  # strict JSON (null for a non-finite figure), written atomically
    if verb != "predict":
        write_tables(metrics, out.with_name(out.stem.replace("metrics", "tables") + ".md"))
    print(f"[moedrive] {verb} done. Run folder: {run_dir}")
    print(f"[moedrive] metrics: {out} (l2_avg={metrics.get('l2_avg')})")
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
    from moedrive.runs import atomic_open

    with atomic_open(run_dir / "predictions.npz", what="predictions") as handle:
        np.savez(handle, expert_names=np.array(expert_names), **arrays)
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

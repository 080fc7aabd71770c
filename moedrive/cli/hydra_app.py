"""Lightning's verbs (fit / validate / test / predict) as a Hydra application.

``moedrive fit experiment=geminus data=synthetic`` composes ``conf/`` (shipped in the package as
``moedrive.conf``), builds the LightningModule and DataModule, and runs the verb in the run folder, which holds
the resolved ``config.yaml``, ``checkpoints/{last,best}.ckpt`` and ``metrics.json``.
"""

from __future__ import annotations

import contextlib
import difflib
import logging
import os
import sys
import traceback
import uuid
from importlib import resources
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from moedrive.cli import VERBS
from moedrive.errors import UserError
from moedrive.registry import ENCODERS, EXPERTS, ROUTERS, Registry, load_plugins

log = logging.getLogger("moedrive")

CONFIG_PACKAGE = "moedrive.conf"

# Hydra group -> (registry, base class the part must subclass, or None)
PART_GROUPS: dict[str, tuple[Registry[Any], str | None]] = {
    "model/image_encoder": (ENCODERS, "ImageEncoder"),
    "model/measurement_encoder": (ENCODERS, "MeasurementEncoder"),
    "model/router": (ROUTERS, None),
    "model/experts": (EXPERTS, None),
}


class ConfigSelectionError(UserError):
    pass


def config_dir() -> Path:
    return Path(str(resources.files(CONFIG_PACKAGE)))


def _group_parts(group: str) -> dict[str, Any]:
    """Registered parts selectable in a Hydra group, by name (base classes compared by name: no import)."""
    registry, base_name = PART_GROUPS[group]
    base = f"moedrive.models.encoders.{base_name}" if base_name else None
    return {entry.name: entry for entry in registry.entries() if base is None or base in entry.bases}


def register_parts_with_hydra() -> None:
    """Make every registered part (plugins included) selectable as ``model/<group>=<name>``, typed.

    Each part's config dataclass becomes the structured schema of its node (moedrive.cli.schema): the option
    itself when no YAML of the same name exists (a YAML of the same name would be "schema-matched" by Hydra,
    a deprecated path), and ``schema/<kind>/<name>`` for YAML presets to extend. Plugin datasets become
    ``data=<name>``; ``schema/loss`` and ``schema/optimizer`` type the loss weights and the optimiser.
    """
    from hydra.core.config_store import ConfigStore

    from moedrive.cli.schema import (
        share_config_store_in_copies,
        store_datasets,
        store_part,
        store_training_schemas,
    )

    load_plugins()
    share_config_store_in_copies()  # fit --help: 160 group lookups without 160 copies of the store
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


#: Set (through ``hydra.job.env_set``) when moedrive, not Hydra, writes the job's ``.hydra/`` files.
HYDRA_SUBDIR_ENV = "MOEDRIVE_HYDRA_SUBDIR"
HYDRA_SUBDIR = ".hydra"


def hydra_subdir_overrides(positional: list[str]) -> list[str]:
    """Hydra overrides that move the writing of ``<run>/.hydra/`` from Hydra into the job, after its checks.

    Hydra writes ``.hydra/config.yaml`` (and ``hydra.yaml``, ``overrides.yaml``) into the run folder before the
    task starts, so a command refused by the job's checks (another config in a finished run's folder, a folder
    in use) would still replace a finished run's record. moedrive turns that off (``hydra.output_subdir=null``)
    and writes the same three files itself once the checks have passed (:func:`save_hydra_files`). An explicit
    ``hydra.output_subdir=...`` on the command line is left to Hydra.
    """
    if any(o.lstrip("+~").startswith("hydra.output_subdir=") for o in positional):
        return []
    return ["hydra.output_subdir=null", f"++hydra.job.env_set.{HYDRA_SUBDIR_ENV}={HYDRA_SUBDIR}"]


def save_hydra_files(cfg: DictConfig, run_dir: Path) -> None:
    """Write what Hydra would have written to ``<run>/.hydra/`` (the composed config, Hydra's node, the task
    overrides), atomically, from the rank-0 process only (see :func:`hydra_subdir_overrides`)."""
    from hydra.core.hydra_config import HydraConfig

    from moedrive.runs import atomic_write_text, process_rank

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
    import contextlib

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
    """Run ``cfg.command`` owning its run folder (lock, attempt record; moedrive.runs); returns the metrics.

    A :class:`moedrive.runs.RunError` (divergence, preemption, a damaged checkpoint, a locked folder) ends the
    run with one ``moedrive: error:`` line and its exit status (1; 128+signal for a preemption). In a
    multirun a diverged job fails alone (the sweep goes on); a preemption stops the whole process.
    """
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    from moedrive.runs import RunError, run_guard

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
    from moedrive.cli.run_config import checkpoint_record, config_callback
    from moedrive.cli.trainer_parts import build_callbacks, build_loggers
    from moedrive.evaluation.tables import write_tables
    from moedrive.runs import atomic_write_text, metrics_path, note_attempt, write_json
    from moedrive.training.datamodule import DrivingDataModule
    from moedrive.training.module import MoEDriveModule
    from moedrive.training.reliability import (
        AtomicCheckpointIO,
        inspect_checkpoint,
        reliability_callbacks,
        resume_checkpoint,
    )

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
        callbacks += reliability_callbacks(run_dir / "checkpoints" / "last.ckpt")
    trainer_cfg = OmegaConf.to_container(cfg.trainer, resolve=True)
    loggers = build_loggers(cfg, run_dir) if trainer_cfg.pop("logger", True) is not False else []
    trainer = L.Trainer(
        **{k: v for k, v in trainer_cfg.items() if v is not None},
        default_root_dir=str(run_dir),
        callbacks=callbacks,
        logger=loggers or False,  # conf/logger/: csv (default), tensorboard, wandb, mlflow, many, none
        plugins=[AtomicCheckpointIO()],  # temp file + fsync + rename; last-prev.ckpt; no non-finite weights
    )
    if trainer.is_global_zero:
        # an evaluation beside a fit's checkpoints keeps the fit's config.yaml (its resume rule reads it)
        config_name = (
            "config.yaml"
            if verb == "fit" or metrics_path(run_dir, verb).name == "metrics.json"
            else (f"config-{verb}.yaml")
        )
        atomic_write_text(run_dir / config_name, OmegaConf.to_yaml(cfg, resolve=True))

    ckpt_path = cfg.ckpt_path
    if verb == "fit":
        if ckpt_path is None and resume_from is not None:  # last.ckpt, else the newest intact one
            chosen = resume_checkpoint(run_dir / "checkpoints", resume_from)
            from moedrive.cli.callbacks import finished_fit

            # a re-run of a finished fit (e.g. only logger= changed): one line, not a resume into 0 steps
            if chosen is not None and (done := finished_fit(run_dir, chosen.global_step, cfg)) is not None:
                return done
            if chosen is not None:
                log.info("resuming from %s", chosen.path)
                print(f"[moedrive] resuming from {chosen.path} (step {chosen.global_step})", flush=True)
                ckpt_path = str(chosen.path)
                note_attempt(resumed_from=ckpt_path, resumed_step=chosen.global_step)
        elif ckpt_path is not None:
            inspect_checkpoint(ckpt_path, for_resume=True)
        trainer.fit(module, datamodule=datamodule, ckpt_path=ckpt_path, weights_only=True)
        if "val" not in module.last_metrics:  # a resumed run that had already finished: measure again
            trainer.validate(module, datamodule=datamodule, verbose=False)
        metrics = module.last_metrics["val"]
    elif verb in ("validate", "test"):
        if ckpt_path is None:
            raise ConfigSelectionError(f"moedrive {verb} needs ckpt_path=<run dir>/checkpoints/last.ckpt")
        measured = inspect_checkpoint(ckpt_path)
        run = trainer.validate if verb == "validate" else trainer.test
        run(module, datamodule=datamodule, ckpt_path=ckpt_path, weights_only=True, verbose=False)
        metrics = module.last_metrics["val" if verb == "validate" else "test"]
        metrics = {**metrics, "ckpt_path": str(measured.path), "ckpt_global_step": measured.global_step}
        metrics["ckpt_epoch"] = measured.epoch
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
        from moedrive.cli.run_config import job_identity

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


def debug_mode(flags: list[str]) -> bool:
    """``--debug`` or ``HYDRA_FULL_ERROR=1``: show full tracebacks instead of one-line errors."""
    return "--debug" in flags or os.environ.get("HYDRA_FULL_ERROR") == "1"


def known_groups() -> list[str]:
    groups = {p.relative_to(config_dir()).as_posix() for p in config_dir().rglob("*") if p.is_dir()}
    return sorted((groups | set(PART_GROUPS)) - {"__pycache__"})


def _first_of_sweeps(overrides: list[str]) -> list[str]:
    """Each sweep override replaced by its first value: one concrete job to validate before launching."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.core.override_parser.types import IntervalSweep

    parser = OverridesParser.create()
    out = []
    for override in overrides:
        parsed = parser.parse_overrides([override])[0]
        if parsed.is_sweep_override():
            if isinstance(parsed.value(), IntervalSweep):  # interval(a,b): an optimising sweeper's range
                out.append(f"{override.partition('=')[0]}={parsed.value().start}")
                continue
            first = next(iter(parsed.sweep_string_iterator()), None)
            if first is None:
                continue
            out.append(f"{override.partition('=')[0]}={first}")
        else:
            out.append(override)
    return out


def compose(overrides: list[str], verb: str = "fit") -> DictConfig:
    """The config ``moedrive <verb>`` would run with (Hydra node included), composed in this process."""
    import warnings

    import hydra
    from hydra.core.global_hydra import GlobalHydra

    if GlobalHydra.instance().is_initialized():  # e.g. after an in-process `moedrive fit`
        GlobalHydra.instance().clear()
    with warnings.catch_warnings(), hydra.initialize_config_module(CONFIG_PACKAGE, version_base="1.3"):
        warnings.filterwarnings("ignore", message=".*validated against ConfigStore schema.*")
        return hydra.compose("config", overrides=[*overrides, f"++command={verb}"], return_hydra_config=True)


def composition_error(exc: BaseException) -> str:
    """Hydra's / OmegaConf's composition errors as one line naming the key."""
    text = " ".join(str(exc).split("\n")[0].split())
    full_key = getattr(exc, "full_key", None)
    cause = exc.__cause__ or exc.__context__
    if full_key is None and cause is not None:
        full_key = getattr(cause, "full_key", None)
        cause_text = " ".join(str(cause).split("\n")[0].split())
        text = f"{text} {cause_text}" if cause_text and cause_text not in text else text
    return f"{full_key}: {text}" if full_key and str(full_key) not in text else text


_GRAMMAR_CHARS = set("=,[]{}()'\" \\$:")


def quote_paths(overrides: list[str]) -> list[str]:
    """Quote values that are existing paths with characters Hydra's override grammar would split on.

    Run folders are named like ``experiment=geminus,seed=1``, so ``ckpt_path=<that>/checkpoints/last.ckpt``
    must reach Hydra as one quoted string.
    """
    out = []
    for override in overrides:
        key, sep, value = override.partition("=")
        quoted = value[:1] in ("'", '"')
        if sep and value and not quoted and _GRAMMAR_CHARS & set(value) and os.path.exists(value):
            value = "'" + value.replace("\\", "\\\\").replace("'", "\\'") + "'"
        out.append(f"{key}{sep}{value}")
    return out


def _unknown_key_hint(message: str, positional: list[str], verb: str) -> str:
    """For "Could not override 'a.b'": a did-you-mean from the keys that node has (``trainer``: Lightning's)."""
    import re

    found = re.search(r"Could not override '([^']+)'", message)
    if not found or "not in struct" not in message:
        return ""
    key = found.group(1)
    parent, _, leaf = key.rpartition(".")
    try:
        base = compose([o for o in positional if o.partition("=")[0].lstrip("+~") != key], verb)
        node = OmegaConf.select(base, parent) if parent else base
        options = [str(k) for k in node] if isinstance(node, DictConfig) else []
    except Exception:  # noqa: BLE001 - a hint only
        options = []
    if parent == "trainer":
        import inspect

        from lightning.pytorch import Trainer

        options += list(inspect.signature(Trainer.__init__).parameters)
    close = difflib.get_close_matches(leaf, options, n=1)
    hint = f" Did you mean {close[0]!r}?" if close else ""
    return f"{hint} (a new key needs a leading +: +{key}=...)"


def preflight(verb: str, positional: list[str], multirun: bool) -> list[str]:
    """Check the command line and the composed config; returns overrides to add (an evaluation's run name)."""
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    from moedrive.cli.checks import check_command_line, check_config, unquote
    from moedrive.cli.run_config import checkpoint_run_name, override_key, read_checkpoint_record

    check_command_line(verb, positional, known_groups(), multirun)
    check_group_overrides(positional)
    extra: list[str] = []
    given = {override_key(o): unquote(o.partition("=")[2]) for o in positional if "=" in o}
    ckpt = given.get("ckpt_path")
    if verb in EVAL_VERBS and ckpt and not multirun and "${" not in ckpt:
        # the evaluation's folder is named after the run the checkpoint comes from, not the default experiment
        name = checkpoint_run_name(read_checkpoint_record(ckpt), ckpt)  # the checkpoint's own run, seed=1 ...
        if name and "experiment" not in given and "run_name" not in given:
            extra.append("run_name='" + name.replace("\\", "\\\\").replace("'", "\\'") + "'")
    try:
        cfg = compose(_first_of_sweeps([*positional, *extra]), verb)
    except (HydraException, OmegaConfBaseException) as exc:
        message = composition_error(exc)
        raise ConfigSelectionError(message + _unknown_key_hint(message, positional, verb)) from exc
    if verb not in EVAL_VERBS:  # an evaluation's model and data come from its checkpoint: checked in the job
        from moedrive.models.encoders import pretrained_weights_disabled

        with pretrained_weights_disabled():  # the job checks the weights, once it knows whether it resumes
            check_config(cfg)
    return extra


def naming_overrides(positional: list[str], multirun: bool) -> list[str]:
    """Hydra overrides that name the run folder(s) from this command line (see moedrive.cli.run_config)."""
    from moedrive.cli.run_config import SWEEP_ID_ENV, name_excluded_keys

    excluded = ",".join(f'"{k}"' for k in name_excluded_keys(positional, multirun))
    out = [f"hydra.job.config.override_dirname.exclude_keys=[{excluded}]"]
    if multirun:
        sweep_id = uuid.uuid4().hex[:12]
        os.environ[SWEEP_ID_ENV] = sweep_id
        out.append(f"++hydra.job.env_set.{SWEEP_ID_ENV}={sweep_id}")
    return out


EVAL_VERBS = ("validate", "test", "predict")


def main(verb: str, overrides: list[str], reinvoked: bool = False) -> int:
    """Run a Lightning verb through Hydra with command-line overrides (``-m`` for multirun).

    Mistakes end in one line on stderr and exit status 2 (``--debug`` or ``HYDRA_FULL_ERROR=1`` show the
    traceback). ``reinvoked`` is a DDP launcher re-running this command line: it is passed through untouched.
    """
    import hydra

    from moedrive.cli.run_config import register_resolvers

    flags, positional = split_hydra_flags(overrides)
    positional = quote_paths(positional)
    debug = debug_mode(flags)
    flags = [f for f in flags if f != "--debug"]
    multirun = "-m" in flags or "--multirun" in flags
    register_parts_with_hydra()
    register_resolvers()
    if not reinvoked:
        from moedrive.cli.checks import check_config_sources

        check_config_sources(flags)  # a user's -cd/-cp folder: no Python tags, before Hydra reads a file
    if not reinvoked and not {"--help", "-h", "--hydra-help", "--info", "-i", "--cfg", "-c"} & set(flags):
        positional = [*positional, *preflight(verb, positional, multirun)]
    extra = (
        [] if reinvoked else [*naming_overrides(positional, multirun), *hydra_subdir_overrides(positional)]
    )

    @hydra.main(config_path=f"pkg://{CONFIG_PACKAGE}", config_name="config", version_base="1.3")
    def _app(cfg: DictConfig) -> float | None:
        import yaml

        from moedrive.cli.callbacks import failed_job, sweep_objective
        from moedrive.cli.checks import yaml_error_line

        try:  # the monitored metric: what an optimising sweeper (hydra/sweeper=optuna) minimises
            return sweep_objective(run_verb(cfg), cfg)
        except (UserError, yaml.YAMLError) as exc:
            if debug:
                traceback.print_exc()
            message = yaml_error_line(exc) if isinstance(exc, yaml.YAMLError) else str(exc)
            print(f"moedrive: error: {message}", file=sys.stderr, flush=True)
            if multirun:  # one failed row in the sweep's table; the other jobs go on
                return failed_job(cfg, UserError(message))
            raise SystemExit(2) from None
        except Exception as exc:
            if not multirun:
                raise
            traceback.print_exc()
            return failed_job(cfg, exc)

    command = [] if reinvoked else [f"++command={verb}"]
    # flags last: `--info` with no argument must not swallow the first override
    sys.argv = [sys.argv[0], *command, *positional, *extra, *flags]
    try:
        _app()
    except SystemExit as exc:  # Hydra exits on its own errors; pass the code through
        return int(exc.code or 0)
    from moedrive.cli.callbacks import sweep_failures

    return 1 if multirun and sweep_failures() else 0  # a failed job: its row is marked in the table

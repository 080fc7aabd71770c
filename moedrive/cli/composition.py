"""From a ``moedrive <verb>`` command line to the config it runs with, checked before Hydra starts a job.

Hydra's own flags apart from the overrides (:func:`split_hydra_flags`), paths quoted for Hydra's grammar
(:func:`quote_paths`), the composed config checked in this process (:func:`preflight`, one line naming the key on
a mistake), and the overrides that name the run folder and move the ``.hydra/`` record into the job
(:func:`naming_overrides`, :func:`hydra_subdir_overrides`).
"""

from __future__ import annotations

import difflib
import os
import uuid

from omegaconf import DictConfig, OmegaConf

from moedrive.cli import EVAL_VERBS
from moedrive.cli.config_groups import (
    CONFIG_PACKAGE,
    ConfigSelectionError,
    check_group_overrides,
    known_groups,
)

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
        # quoted: Hydra reads an unquoted id such as 5e1234567890 as a float (inf), and the jobs would then
        # carry another id than the launcher's, leaving the sweep without its ablation table
        out.append(f"++hydra.job.env_set.{SWEEP_ID_ENV}='{sweep_id}'")
    return out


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

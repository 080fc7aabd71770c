"""Lightning's verbs (fit / validate / test / predict) as a Hydra application: the thin entry point.

``moedrive fit experiment=geminus data=synthetic`` composes ``conf/`` (shipped in the package as
``moedrive.conf``), builds the LightningModule and DataModule, and runs the verb in the run folder, which holds
the resolved ``config.yaml``, ``checkpoints/{last,best}.ckpt`` and ``metrics.json``.

Composition (config groups, override checks, the preflight) lives in :mod:`moedrive.cli.config_groups` and
:mod:`moedrive.cli.composition`; running the composed config in :mod:`moedrive.cli.running`. This module only
joins the two through ``@hydra.main``.
"""

from __future__ import annotations

import sys
import traceback

from omegaconf import DictConfig

from moedrive.cli.composition import (
    debug_mode,
    hydra_subdir_overrides,
    naming_overrides,
    preflight,
    quote_paths,
    split_hydra_flags,
)
from moedrive.cli.config_groups import CONFIG_PACKAGE, register_parts_with_hydra
from moedrive.cli.running import run_verb
from moedrive.errors import UserError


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

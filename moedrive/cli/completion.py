"""Shell completion for ``moedrive <verb> key=value ...`` (Hydra's completion, adapted to a verb-first CLI).

Install it once per shell (bash or zsh with bashcompinit; fish with ``install=fish``)::

    eval "$(moedrive -sc install=bash)"          # or: moedrive fit -sc install=bash

The script Hydra prints calls ``moedrive -sc query=bash`` with the command line being completed in
``COMP_LINE``. Hydra's own query treats every word after the program name as an override, so the verb would
break it: here the verb is completed on its own (``moedrive f<TAB>`` -> ``fit``) and removed from the line
before Hydra completes the overrides (``moedrive fit model/router=d<TAB>`` -> ``dual_aware``).
"""

from __future__ import annotations

import os
import shlex
import sys

from moedrive.cli.commands import command_names

FLAGS = ("-sc", "--shell-completion")


def _complete_command(line: str) -> str | None:
    """The candidates for the verb itself when the cursor is still on it, else None (Hydra completes)."""
    try:
        words = shlex.split(line)
    except ValueError:
        words = line.split()
    if line.endswith(" "):
        words.append("")
    if len(words) <= 2:  # "moedrive", "moedrive f"
        prefix = words[1] if len(words) == 2 else ""
        return " ".join(c for c in command_names() if c.startswith(prefix))
    return None


def _without_verb(line: str) -> str:
    """``moedrive fit a=1 b`` -> ``moedrive a=1 b`` (spacing after the program name kept)."""
    head, _, rest = line.lstrip().partition(" ")
    _, _, after_verb = rest.lstrip().partition(" ")
    return f"{head} {after_verb}"


def main(args: list[str]) -> int:
    """Handle ``[VERB] -sc install=SHELL|uninstall=SHELL|query=SHELL``."""
    flag_at = next(i for i, a in enumerate(args) if a in FLAGS)
    action = args[flag_at + 1] if flag_at + 1 < len(args) else ""
    if action.partition("=")[0] not in ("install", "uninstall", "query"):
        print(
            "usage: moedrive -sc install=bash|uninstall=bash|query=bash (also zsh via bash, fish)",
            file=sys.stderr,
        )
        return 2
    if action.startswith("query="):
        line = os.environ.get("COMP_LINE", "")
        candidates = _complete_command(line)
        if candidates is not None:
            print(candidates)
            return 0
        os.environ["COMP_LINE"] = _without_verb(line)
    return _run_hydra_completion(action)


def _run_hydra_completion(action: str) -> int:
    import hydra
    from omegaconf import DictConfig

    from moedrive.cli.config_groups import CONFIG_PACKAGE, register_parts_with_hydra

    register_parts_with_hydra()  # plugin parts complete too

    @hydra.main(config_path=f"pkg://{CONFIG_PACKAGE}", config_name="config", version_base="1.3")
    def _app(cfg: DictConfig) -> None:  # never runs: Hydra only completes
        raise AssertionError("shell completion ran the app")

    argv = sys.argv
    sys.argv = [argv[0], "-sc", action]
    try:
        _app()
    except SystemExit as exc:
        return int(exc.code or 0)
    finally:
        sys.argv = argv
    return 0

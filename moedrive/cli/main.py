"""The ``moedrive`` command: Lightning's verbs through Hydra, plus the tools around them.

moedrive fit|validate|test|predict [hydra overrides]   train / evaluate (see docs/configuration.md)
moedrive tau-sweep [hydra overrides] ckpt_path=...      open-loop figures for tau = 0.0 ... 1.0 in one pass
moedrive summary [hydra overrides] [--json FILE]        parameter counts per part of the composed policy
moedrive plugins list [PATTERN]                         registered encoders, routers, experts
moedrive data index ROOT [--out DIR] [--strict]         index Bench2Drive clips
moedrive b2d-score RESULTS.json [--json OUT]            Bench2Drive DS / SR / abilities
moedrive sim record ...                                  record expert clips in the embedded simulator
moedrive drive ...                                       closed-loop evaluation in the embedded simulator
moedrive bench [--out FILE]                              performance benchmarks (ratios)
moedrive export --ckpt CKPT --expert NAME|routed --out F  the policy as a torch.export program (deployment)
moedrive convert tcp ZOO.ckpt --out OUT.ckpt             Bench2DriveZoo TCP -> a SingleExpert checkpoint
moedrive demo                                            the main job: record, train, evaluate, report
moedrive study [--seeds 0,1,2] [--variants ...]          seeds x variants with 95% intervals (docs/study.md)
moedrive --version                                       the installed version
"""

from __future__ import annotations

import os
import sys
import traceback

from moedrive.cli import VERBS
from moedrive.cli.commands import TOOLS, command_names
from moedrive.errors import UserError
from moedrive.registry import PluginLoadError, RegistryError


def package_version() -> str:
    """The installed distribution's version (pyproject.toml), or the source tree's when not installed."""
    import importlib.metadata

    try:
        return importlib.metadata.version("moedrive")
    except importlib.metadata.PackageNotFoundError:
        import moedrive

        return str(getattr(moedrive, "__version__", "unknown"))


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(__doc__)
        return 0
    if args[0] in ("--version", "-V"):
        print(f"moedrive {package_version()}")
        return 0
    from moedrive.cli.logs import quiet_library_warnings

    quiet_library_warnings()
    from moedrive.cli.plugins import disable_from_overrides

    disable_from_overrides(args)  # plugins.disable=[name]: skip a broken plugin (docs/plugins.md)
    # `moedrive [fit] -sc install=bash`: shell completion (docs/configuration.md)
    if {"-sc", "--shell-completion"} & set(args[:2]):
        from moedrive.cli.completion import main as completion_main

        return completion_main(args)
    verb, rest = args[0], args[1:]
    reinvoked = verb.lstrip("+").startswith("command=") and verb.split("=", 1)[1] in VERBS
    if reinvoked:  # a DDP launcher re-running the rewritten command line in each process
        verb, rest = verb.split("=", 1)[1], args
    from moedrive.runs import RunError  # stdlib only: a light command stays light

    try:
        if verb in VERBS:
            from moedrive.cli.hydra_app import main as hydra_main

            return hydra_main(verb, rest, reinvoked=reinvoked)
        if verb in TOOLS:
            return TOOLS[verb](rest)
    except (UserError, RegistryError, PluginLoadError) as exc:
        if "--debug" in args or os.environ.get("HYDRA_FULL_ERROR") == "1":
            traceback.print_exc()
        print(f"moedrive: error: {exc}", file=sys.stderr)
        return 2
    except (
        RunError
    ) as exc:  # a full disk (FileWriteError), a locked run folder ...: one line, its exit status
        if "--debug" in args or os.environ.get("HYDRA_FULL_ERROR") == "1":
            traceback.print_exc()
        print(f"moedrive: error: {exc}", file=sys.stderr)
        return int(getattr(exc, "exit_code", 1))
    known = command_names()
    import difflib

    close = difflib.get_close_matches(verb, known, n=1)
    hint = f" Did you mean {close[0]!r}?" if close else ""
    print(f"moedrive: unknown command {verb!r}.{hint} Commands: {', '.join(known)}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())

"""The table of ``moedrive``'s tools (every command that is not a Lightning verb), each imported only when run.

:mod:`moedrive.cli.main` dispatches through it and :mod:`moedrive.cli.completion` completes its names; both
import it, neither imports the other.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable

from moedrive.cli import VERBS


def _tool(module: str, function: str = "main") -> Callable[[list[str]], int]:
    def run(argv: list[str]) -> int:
        return int(getattr(importlib.import_module(module), function)(argv) or 0)

    return run


def _sim(argv: list[str]) -> int:
    if not argv or argv[0] != "record":
        print("usage: moedrive sim record --out DIR [--routes-per-type N] [--seed S]", file=sys.stderr)
        return 2
    return _tool("moedrive.cli.sim", "record_main")(argv[1:])


def _data(argv: list[str]) -> int:
    return _tool("moedrive.cli.data")(argv)


TOOLS: dict[str, Callable[[list[str]], int]] = {
    "plugins": _tool("moedrive.cli.plugins"),
    "data": _data,
    "b2d-score": _tool("moedrive.cli.b2d_score"),
    "sim": _sim,
    "drive": _tool("moedrive.cli.sim", "drive_main"),
    "bench": _tool("moedrive.bench.cli"),
    "demo": _tool("moedrive.demo"),
    "study": _tool("moedrive.study.cli"),
    "tau-sweep": _tool("moedrive.cli.tau_sweep"),
    "summary": _tool("moedrive.cli.summary"),
    "export": _tool("moedrive.export"),
    "convert": _tool("moedrive.convert"),
}


def command_names() -> list[str]:
    """Every command ``moedrive`` knows: the verbs, then the tools."""
    return [*VERBS, *TOOLS]

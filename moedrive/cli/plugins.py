"""``moedrive plugins list [PATTERN]``: every registered part, where it comes from, and its Hydra group.

PATTERN is a shell-style glob (``'*aware'``) or, without glob characters, a substring (``rout``), matched
against each part's name and its Hydra group (``rout`` lists every router, ``model/experts`` every expert
bank); a PATTERN that matches nothing is one line and exit status 1. A plugin that
fails to import does not take this command down: it is listed with the reason and how to skip it, and the
command exits with status 1 so that scripts notice.
"""

from __future__ import annotations

import argparse
import sys

from moedrive.registry import (
    DATASETS,
    DISABLE_ENV,
    ENTRY_POINT_GROUP,
    load_plugins,
    name_matches,
    plugin_failures,
    skipped_plugins,
    tolerate_plugin_failures,
)

HEADER = ("GROUP", "NAME", "SOURCE", "CLASS")


def _rows(pattern: str) -> list[tuple[str, str, str, str]]:
    from moedrive.cli.config_groups import PART_GROUPS, _group_parts

    groups = [(group, registry, _group_parts(group)) for group, (registry, _) in PART_GROUPS.items()]
    groups.append(("data", DATASETS, {e.name: None for e in DATASETS.entries()}))
    rows = []
    for group, registry, names in groups:
        group_matches = any(name_matches(g, pattern) for g in (group, group.rsplit("/", 1)[-1]))
        for name in names:
            if not (group_matches or name_matches(name, pattern)):
                continue
            entry = registry.get(name)
            source = f"plugin {entry.plugin}" if entry.plugin else "built-in"
            rows.append((group, name, source, f"{entry.module}.{entry.qualname}"))
    return rows


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="moedrive plugins", description="List registered moedrive parts.")
    sub = parser.add_subparsers(dest="action", required=True)
    listing = sub.add_parser("list", help="list parts (optionally matching a glob or a substring)")
    listing.add_argument("pattern", nargs="?", default="*")
    args = parser.parse_args([a for a in argv if a.lstrip("+").partition("=")[0] != DISABLE_KEY])

    tolerate_plugin_failures()  # list what loaded; the broken ones are reported below
    load_plugins(strict=False)
    rows = _rows(args.pattern)
    if not rows:
        print(f"moedrive plugins: no part or group matches {args.pattern!r}", file=sys.stderr)
        return 1
    width = [max(len(r[i]) for r in [*rows, HEADER]) for i in range(4)]
    print("  ".join(h.ljust(w) for h, w in zip(HEADER, width)).rstrip())
    for row in rows:
        print("  ".join(c.ljust(w) for c, w in zip(row, width)).rstrip())
    print(
        f"\n{len(rows)} parts; select one with e.g. model/router=<name> or data=<name>. Plugins register via "
        f"the '{ENTRY_POINT_GROUP}' entry-point group."
    )
    for name in skipped_plugins():
        print(f"plugin {name!r}: disabled (plugins.disable / {DISABLE_ENV})")
    failures = plugin_failures()
    for name, reason in sorted(failures.items()):
        print(
            f"BROKEN {reason}\n  skip it with {DISABLE_ENV}={name} or plugins.disable=[{name}]",
            file=sys.stderr,
        )
    return 1 if failures else 0


DISABLE_KEY = "plugins.disable"


def disable_from_overrides(overrides: list[str]) -> list[str]:
    """Apply ``plugins.disable=[a,b]`` (also ``+``/``++`` forms, or a single name) from a command line.

    Plugins load before Hydra composes the config (their parts become config options), so the key is read
    from the command line here rather than from the composed config. Returns the names disabled.
    """
    names: list[str] = []
    for override in overrides:
        key, sep, value = override.lstrip("+").partition("=")
        if key != DISABLE_KEY or not sep:
            continue
        value = value.strip()
        if value.startswith("[") and value.endswith("]"):
            value = value[1:-1]
        names += [n.strip().strip("'\"") for n in value.split(",") if n.strip()]
    if names:
        from moedrive.registry import disable_plugins

        disable_plugins(names)
    return names

"""``moedrive plugins list [PATTERN]``: every registered part, where it comes from, and its Hydra group."""

from __future__ import annotations

import argparse

from moedrive.cli.hydra_app import PART_GROUPS, _group_parts
from moedrive.registry import ENTRY_POINT_GROUP, load_plugins


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="moedrive plugins", description="List registered moedrive parts.")
    sub = parser.add_subparsers(dest="action", required=True)
    listing = sub.add_parser("list", help="list parts (optionally matching a shell-style pattern)")
    listing.add_argument("pattern", nargs="?", default="*")
    args = parser.parse_args(argv)

    load_plugins()
    rows = []
    for group, (registry, _) in PART_GROUPS.items():
        for name in _group_parts(group):
            if name not in registry.list(args.pattern):
                continue
            entry = registry.get(name)
            source = f"plugin {entry.plugin}" if entry.plugin else "built-in"
            rows.append((group, name, source, f"{entry.module}.{entry.cls.__qualname__}"))
    width = [max(len(r[i]) for r in rows + [("GROUP", "NAME", "SOURCE", "CLASS")]) for i in range(4)]
    print("  ".join(h.ljust(w) for h, w in zip(("GROUP", "NAME", "SOURCE", "CLASS"), width)))
    for row in rows:
        print("  ".join(c.ljust(w) for c, w in zip(row, width)))
    print(
        f"\n{len(rows)} parts; select one with e.g. model/router=<name>. Plugins register via the "
        f"'{ENTRY_POINT_GROUP}' entry-point group."
    )
    return 0

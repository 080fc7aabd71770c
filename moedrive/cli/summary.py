"""``moedrive summary [hydra overrides] [--json FILE]``: parameter counts of the policy a config builds.

The config is composed exactly as ``moedrive fit`` composes it (the package's ``conf/``, registered parts and
plugins selectable by name), the policy is built without a Trainer and without pretrained weights (the counts do
not depend on them, and nothing is downloaded), and a table of parameters per part is printed: image encoder,
measurement encoder, shared join (when the layout has one), router, each expert by name, speed head, plus the
width of the feature the router reads. ``--json FILE`` writes
``{"total": int, "parts": {name: int}, "experts": {expert_name: int}, "router_input_dim": int}``.

    moedrive summary experiment=geminus model/image_encoder=resnet34
    moedrive summary experiment=geminus model/image_encoder=resnet34 model/join=shared --json counts.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any


def compose_config(overrides: list[str]) -> Any:
    """The composed config of ``moedrive fit <overrides>``: the CLI's own composition (same package config, same
    typed parts and plugins, same override checks); a composition error is one line naming the key."""
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    from moedrive.cli.composition import compose, composition_error
    from moedrive.cli.config_groups import (
        ConfigSelectionError,
        check_group_overrides,
        register_parts_with_hydra,
    )
    from moedrive.cli.run_config import register_resolvers

    register_parts_with_hydra()
    register_resolvers()
    check_group_overrides(overrides)
    try:
        return compose(overrides, "fit")
    except (HydraException, OmegaConfBaseException) as exc:
        raise ConfigSelectionError(composition_error(exc)) from exc


def summarize(overrides: list[str]) -> dict[str, Any]:
    """Parameter counts (see :func:`moedrive.models.policy.parameter_summary`) of the composed config's policy."""
    from omegaconf import OmegaConf

    from moedrive.models.policy import build_policy, parameter_summary

    cfg = compose_config(overrides)
    model = OmegaConf.to_container(cfg.model, resolve=True)
    return parameter_summary(build_policy(model, pretrained=False))  # type: ignore[arg-type]


def format_table(summary: dict[str, Any]) -> str:
    total = summary["total"]
    rows: list[tuple[str, int]] = []
    for part, count in summary["parts"].items():
        rows.append((part, count))
        if part == "experts":
            rows += [(f"  {name}", n) for name, n in summary["experts"].items()]
    width = max(len(name) for name, _ in rows + [("total", 0)])
    lines = [
        f"{'part'.ljust(width)}  {'parameters':>12}  {'share':>6}",
        f"{'-' * width}  {'-' * 12}  {'-' * 6}",
    ]
    for name, count in rows:
        lines.append(f"{name.ljust(width)}  {count:>12,}  {100 * count / max(total, 1):>5.1f}%")
    lines.append(f"{'total'.ljust(width)}  {total:>12,}")
    lines.append(f"router input width: {summary['router_input_dim']}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="moedrive summary",
        description="Parameter counts per part of the policy a config builds (composed as `moedrive fit` does).",
    )
    parser.add_argument("overrides", nargs="*", help="Hydra overrides, e.g. experiment=geminus")
    parser.add_argument(
        "--json", type=Path, default=None, metavar="FILE", help="also write the counts as JSON"
    )
    args = parser.parse_args(argv)
    try:
        summary = summarize(list(args.overrides))
    except ValueError as exc:  # composition errors, the parts' value checks, weights that cannot be had
        print(f"moedrive summary: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    print(format_table(summary))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(summary, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

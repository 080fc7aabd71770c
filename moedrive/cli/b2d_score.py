"""``moedrive b2d-score RESULTS.json [...] [--json OUT] [--routes-total 220] [--abilities bench2drive|embedded]``

Driving Score, Success Rate, the five ability success rates and their mean from Bench2Drive leaderboard results
files (see :mod:`moedrive.evaluation.b2d_score` for the exact semantics and their sources). Several files, or a
directory of them (the per-process files of a multi-GPU evaluation), are scored as one evaluation. Also runnable as
``python -m moedrive.cli.b2d_score``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from moedrive.evaluation.b2d_score import (
    ABILITY_TABLES,
    BENCH2DRIVE_ROUTES_TOTAL,
    DUPLICATE_POLICIES,
    ResultsFormatError,
    format_report,
    load_results,
    merge_results,
    results_files,
    score_results,
    warnings_for,
)


def _routes_total(text: str) -> int | None:
    if text.lower() in ("auto", "none"):
        return None
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--routes-total must be a positive integer or 'auto', got {text!r}"
        ) from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"--routes-total must be positive, got {value}")
    return value


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="moedrive b2d-score",
        description="Bench2Drive Driving Score / Success Rate / abilities from leaderboard results files.",
    )
    p.add_argument(
        "results", nargs="+", help="results JSON file(s) (_checkpoint.records), or a directory of them"
    )
    p.add_argument("--json", metavar="OUT", help="also write the scores as JSON to OUT")
    p.add_argument(
        "--routes-total",
        type=_routes_total,
        default=BENCH2DRIVE_ROUTES_TOTAL,
        metavar="N",
        help="routes in the benchmark; missing ones count as zero (default 220; 'auto' = the routes scored)",
    )
    p.add_argument(
        "--abilities",
        choices=ABILITY_TABLES,
        default="bench2drive",
        help="ability lists: Bench2Drive's closed-loop lists, or moedrive's embedded simulator scenario types",
    )
    p.add_argument(
        "--duplicates",
        choices=DUPLICATE_POLICIES,
        default="last",
        help="records sharing a route id: keep the last (leaderboard resume semantics, default), the first "
        "(Bench2Drive's ability script) or all (Bench2Drive's merge_route_json.py)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(sys.argv[1:] if argv is None else argv)
    try:
        files = results_files(args.results)
        parts = [(str(f), load_results(f)) for f in files]
        data = merge_results(parts)
        source = parts[0][0] if len(parts) == 1 else f"{len(parts)} files"
        result = score_results(
            data, args.routes_total, args.abilities, duplicates=args.duplicates, source=source
        )
    except (ResultsFormatError, ValueError) as exc:
        print(f"moedrive b2d-score: error: {exc}", file=sys.stderr)
        return 2
    result["sources"] = [str(f) for f in files]
    print(format_report(result, source))
    for warning in warnings_for(result):
        print(f"moedrive b2d-score: warning: {warning}", file=sys.stderr)
    if args.json:
        out = Path(args.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""``moedrive b2d-score RESULTS.json [...] [--json OUT] [--routes-total N|auto] [--abilities bench2drive|embedded]``

Driving Score, Success Rate, the five ability success rates and their mean from Bench2Drive leaderboard results
files (the metric's exact semantics and their sources: :mod:`moedrive.evaluation.score`; the route total and
duplicates: :mod:`moedrive.evaluation.b2d_score`). Several files, or a directory of them (the per-process files
of a multi-GPU evaluation), are scored as one evaluation. The number of routes divided by is the files' own
``_checkpoint.progress`` total (Bench2Drive's 220 for a file without one), unless ``--routes-total`` says
otherwise; it is printed beside the scores and written as ``routes_total`` (with ``routes_total_origin``) to
``--json``. Also runnable as ``python -m moedrive.cli.b2d_score``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from moedrive.evaluation.b2d_score import (
    BENCH2DRIVE_ROUTES_TOTAL,
    DUPLICATE_POLICIES,
    ROUTES_TOTAL_FROM_FILE,
    format_report,
    routes_total_of,
    score_results,
    warnings_for,
)
from moedrive.evaluation.results_file import ResultsFormatError, load_results, merge_results, results_files
from moedrive.evaluation.score import ABILITY_TABLES


def _routes_total(text: str) -> int | str | None:
    if text.lower() in ("auto", "none"):
        return None
    if text.lower() == ROUTES_TOTAL_FROM_FILE:
        return ROUTES_TOTAL_FROM_FILE
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--routes-total must be a positive integer, 'auto' or 'file', got {text!r}"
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
        default=ROUTES_TOTAL_FROM_FILE,
        metavar="N",
        help="routes in the benchmark; missing ones count as zero. Default 'file': the results' "
        "_checkpoint.progress total (summed over files), or Bench2Drive's 220 when they have none; "
        "'auto' = the routes scored",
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


def _json_out(text: str | None) -> Path | None:
    """``--json OUT``, checked before any scoring: a file path, not a folder."""
    if not text:
        return None
    out = Path(text).expanduser()
    if out.is_dir():
        raise ResultsFormatError(
            f"--json {text}: is a folder; give a file name such as {out / 'scores.json'}"
        )
    return out


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(sys.argv[1:] if argv is None else argv)
    try:
        out = _json_out(args.json)
        files = results_files(args.results)
        parts = [(str(f), load_results(f)) for f in files]
        data = merge_results(parts)
        source = parts[0][0] if len(parts) == 1 else f"{len(parts)} files"
        total, origin = routes_total_of(parts, args.routes_total)
        result = score_results(
            data,
            total,
            args.abilities,
            duplicates=args.duplicates,
            source=source,
            routes_total_origin=origin,
        )
    except (ResultsFormatError, ValueError) as exc:
        print(f"moedrive b2d-score: error: {exc}", file=sys.stderr)
        return 2
    except (TypeError, KeyError, IndexError, AttributeError, OverflowError, RecursionError) as exc:
        # a file of the right outline whose values have shapes the checks did not foresee: still one line
        where = files[0] if len(files) == 1 else f"{len(files)} files"
        print(
            f"moedrive b2d-score: error: {where}: not a Bench2Drive results file "
            f"({type(exc).__name__}: {str(exc)[:200]})",
            file=sys.stderr,
        )
        return 2
    result["sources"] = [str(f) for f in files]
    print(format_report(result, source))
    warnings = warnings_for(result)
    if len(files) > 1 and origin == "_checkpoint.progress" and total != BENCH2DRIVE_ROUTES_TOTAL:
        warnings.append(
            f"the {len(files)} files' _checkpoint.progress totals sum to {total} routes, not Bench2Drive's "
            f"{BENCH2DRIVE_ROUTES_TOTAL}; if a part's file is missing, pass --routes-total {BENCH2DRIVE_ROUTES_TOTAL}"
        )
    for warning in warnings:
        print(f"moedrive b2d-score: warning: {warning}", file=sys.stderr)
    if out is not None:
        from moedrive.runs import FileWriteError, write_json

        try:  # atomically: a full disk keeps the previous OUT intact
            write_json(out, result, what="scores")
        except FileWriteError as exc:
            print(f"moedrive b2d-score: error: {exc}", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

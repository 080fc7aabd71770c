"""``moedrive data index ROOT``: scan Bench2Drive clips once and write the index that training reuses.

    moedrive data index ROOT [--out DIR] [--strict] [--camera rgb_front] [--cache] [--workers N] ...

Prints clips and samples per subset and split, and writes ``index_summary.json`` beside the index. Bad clips
are skipped and listed with their reason; ``--strict`` stops at the first one instead (exit status 1, the
message names the clip, file, key and value). Also runnable as ``python -m moedrive.cli.data index ROOT``.
"""

from __future__ import annotations

import argparse
import os
import sys

from moedrive.data.bench2drive.clips import CACHE_DIRNAME, SUMMARY_FILENAME
from moedrive.data.bench2drive.errors import ClipError, ConfigError
from moedrive.data.bench2drive.index import build_index
from moedrive.data.bench2drive.samples import NAN_HEADING_MODES
from moedrive.data.bench2drive.scan import ScanOptions
from moedrive.data.bench2drive.summary import format_table
from moedrive.scenarios import SCENARIO_TABLES


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="moedrive data", description="Bench2Drive data tools.")
    commands = parser.add_subparsers(dest="command", required=True)
    index = commands.add_parser(
        "index",
        help="scan clips and write the sample index",
        description="Scan every clip folder under ROOT once and write the sample index, its summary and "
        "(with --cache) the resized-frame cache.",
    )
    index.add_argument("root", metavar="ROOT", help="folder of clip folders")
    index.add_argument("--out", metavar="DIR", help="where to write the index (default: ROOT)")
    index.add_argument(
        "--strict", action="store_true", help="fail on the first bad clip instead of skipping it"
    )
    index.add_argument(
        "--camera", default="rgb_front", help="camera folder the samples use (default: rgb_front)"
    )
    index.add_argument(
        "--cache", action="store_true", help="also write every sample frame resized (frame cache)"
    )
    index.add_argument(
        "--image-size",
        type=int,
        nargs=2,
        default=[256, 900],
        metavar=("H", "W"),
        help="size of the cached frames (default: 256 900)",
    )
    index.add_argument(
        "--crop",
        type=int,
        nargs=4,
        metavar=("TOP", "BOTTOM", "LEFT", "RIGHT"),
        help="pixel box applied before the cache's resize (default: none)",
    )
    index.add_argument(
        "--workers",
        type=int,
        default=min(8, os.cpu_count() or 1),
        help="scan processes; 0 scans in this process (default: up to 8)",
    )
    index.add_argument(
        "--no-teacher", action="store_true", help="do not require expert_assessment teacher targets"
    )
    index.add_argument(
        "--scenario-table",
        default="bench2drive",
        choices=sorted(SCENARIO_TABLES),
        help="scenario type -> subset table (default: bench2drive)",
    )
    index.add_argument(
        "--nan-heading",
        default="skip",
        choices=NAN_HEADING_MODES,
        help="a NaN heading at a sample frame: skip the clip, or treat it as 0 like GEMINUS (default: skip)",
    )
    index.add_argument(
        "--val-clips",
        metavar="FILE",
        help="validation clip list for the split counts (default: the 50 official clips)",
    )
    index.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def _index(args: argparse.Namespace) -> int:
    options = ScanOptions(
        camera=args.camera,
        teacher=not args.no_teacher,
        scenario_table=args.scenario_table,
        nan_heading=args.nan_heading,
    )
    out = args.out if args.out is not None else args.root
    try:
        index, summary = build_index(
            args.root,
            out,
            options,
            strict=args.strict,
            workers=max(0, args.workers),
            progress=False if args.no_progress else None,
            cache_size=tuple(args.image_size) if args.cache else None,
            cache_crop=tuple(args.crop) if args.crop else None,
            val_clips=args.val_clips,
        )
    except ClipError as exc:
        print(f"moedrive data index: error (--strict): {exc}", file=sys.stderr)
        return 1
    except ConfigError as exc:
        print(f"moedrive data index: error: {exc}", file=sys.stderr)
        return 2
    print(format_table(summary))
    print(f"index: {index.directory} ({index.n_samples} samples, {len(index.clips)} clips)")
    print(f"summary: {os.path.join(out, SUMMARY_FILENAME)}")
    if args.cache:
        print(f"frame cache: {index.index_dir / CACHE_DIRNAME} ({args.image_size[0]}x{args.image_size[1]})")
    return 0


def main(argv: list[str]) -> int:
    """Entry point of ``moedrive data ...`` (``argv`` is what follows ``data``); returns the exit status."""
    try:
        args = _parser().parse_args(argv)
    except SystemExit as exc:  # argparse: usage errors (2) and --help (0)
        return int(exc.code or 0)
    if args.command == "index":
        return _index(args)
    return 2  # pragma: no cover - argparse rejects other commands


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

"""``moedrive data index ROOT``: scan Bench2Drive clips once and write the index that training reuses.

    moedrive data index ROOT [--out DIR] [--strict] [--camera rgb_front] [--cache] [--workers N] ...
    moedrive data verify ARCHIVES_DIR --clips bench2drive_base_1000.json
    moedrive data extract ARCHIVES_DIR --clips bench2drive_base_1000.json --out ROOT

Prints clips and samples per subset and split, and writes ``index_summary.json`` beside the index. Bad clips
are skipped and listed with their reason; ``--strict`` stops at the first one instead (exit status 1, the
message names the clip, file, key and value). Also runnable as ``python -m moedrive.cli.data index ROOT``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from moedrive.data.bench2drive.cache import CACHE_FORMATS, DEFAULT_FORMAT, DEFAULT_QUALITY
from moedrive.data.bench2drive.clips import SUMMARY_FILENAME
from moedrive.data.bench2drive.errors import ClipError, ConfigError
from moedrive.data.bench2drive.index import build_index
from moedrive.data.bench2drive.samples import NAN_HEADING_MODES
from moedrive.data.bench2drive.stored import ScanOptions
from moedrive.data.bench2drive.summary import format_table
from moedrive.subsets import SCENARIO_TABLES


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
        "--camera",
        default="rgb_front",
        help="camera folder the samples use, or tcp_three (left, front and right stitched as TCP does; "
        "default: rgb_front)",
    )
    index.add_argument(
        "--cache",
        action="store_true",
        help="also write every sample frame resized and re-encoded (frame cache); reports its size, build "
        "time and read speed (imports torch for the read test)",
    )
    index.add_argument(
        "--cache-dir",
        metavar="DIR",
        help="base folder of the frame cache (default: $XDG_CACHE_HOME/moedrive or ~/.cache/moedrive; "
        "training finds it there, or set data.dataset.cache_dir to the same DIR)",
    )
    index.add_argument(
        "--cache-format",
        choices=CACHE_FORMATS,
        default=DEFAULT_FORMAT,
        help=f"how cached frames are stored (default: {DEFAULT_FORMAT}; see docs/performance.md)",
    )
    index.add_argument(
        "--cache-quality",
        type=int,
        default=DEFAULT_QUALITY,
        help=f"JPEG quality of a jpeg cache (default: {DEFAULT_QUALITY})",
    )
    index.add_argument(
        "--measure",
        type=int,
        default=256,
        metavar="N",
        help="with --cache: time reading N samples from the cache and from the JPEGs (0: skip; default 256)",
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
        default="zero",
        choices=NAN_HEADING_MODES,
        help="a NaN heading at a sample frame: treat it as 0 like TCP's loader (counted in the summary) or "
        "skip the clip (default: zero; --strict refuses it either way)",
    )
    index.add_argument(
        "--val-clips",
        metavar="FILE",
        help="validation clip list for the split counts (default: the 50 official clips)",
    )
    index.add_argument("--no-progress", action="store_true", help="no progress bar")
    _add_archive_commands(commands)
    return parser


def _add_archive_commands(commands: argparse._SubParsersAction) -> None:
    clips_help = (
        "Bench2Drive's clip list JSON ({archive: {sha256, size}}, e.g. bench2drive_base_1000.json) or a list "
        "of {name, sha256[, size]}"
    )
    verify = commands.add_parser(
        "verify",
        help="check clip archives against their published sha256",
        description="Hash every archive the clip list names (found in ROOT or below) and report each missing "
        "or mismatching one by name; exit status 1 if any.",
    )
    verify.add_argument("root", metavar="ROOT", help="folder holding the downloaded <clip>.tar.gz archives")
    verify.add_argument("--clips", required=True, metavar="CLIPLIST.json", help=clips_help)
    verify.add_argument("--no-progress", action="store_true", help="no progress bar")
    extract = commands.add_parser(
        "extract",
        help="verify clip archives and extract the good ones",
        description="Verify each listed archive, then extract only verified ones into OUT (one clip folder "
        "each, via a temp folder renamed when complete and removed on any failure, Ctrl-C or SIGTERM). An "
        "archive holding a link, device or fifo, a member escaping its clip folder, or more bytes or members "
        "than its budget is refused. Clips already in OUT are skipped. Exit status 1 if any archive is "
        "missing, mismatching, refused or cannot be extracted.",
    )
    extract.add_argument("archives", metavar="ARCHIVES_DIR", help="folder holding the <clip>.tar.gz archives")
    extract.add_argument("--clips", required=True, metavar="CLIPLIST.json", help=clips_help)
    extract.add_argument("--out", required=True, metavar="ROOT", help="data root to extract the clips into")
    extract.add_argument(
        "--max-expand-ratio",
        type=float,
        default=None,
        metavar="R",
        help="refuse an archive that expands past R times its listed size (its own size when the list gives "
        "none; default: 20, at least 1 MiB)",
    )
    extract.add_argument(
        "--max-bytes", type=int, metavar="N", help="refuse an archive that expands past N bytes (overrides R)"
    )
    extract.add_argument(
        "--max-members",
        type=int,
        metavar="N",
        help="refuse an archive of more than N members (default 200000)",
    )
    extract.add_argument("--no-progress", action="store_true", help="no progress bar")


def _bar(total: int, desc: str, off: bool):  # noqa: ANN202 - a tqdm bar (shown on a terminal only)
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="archive", disable=True if off else None)


def _verify(args: argparse.Namespace) -> int:
    from moedrive.data.bench2drive.archives import ClipListError, load_clip_list, verify_archives

    try:
        entries = load_clip_list(args.clips)
        with _bar(len(entries), "verifying archives", args.no_progress) as bar:
            checks = verify_archives(args.root, entries, progress=lambda _: bar.update(1))
    except ClipListError as exc:
        print(f"moedrive data verify: error: {exc}", file=sys.stderr)
        return 2
    bad = [c for c in checks if not c.ok]
    for check in bad:
        print(check.line(), file=sys.stderr)
    print(f"verified {len(checks) - len(bad)} of {len(checks)} archives; {len(bad)} missing or mismatching")
    return 1 if bad else 0


def _extract(args: argparse.Namespace) -> int:
    from moedrive.data.bench2drive.archives import (
        DEFAULT_EXPAND_RATIO,
        DEFAULT_MAX_MEMBERS,
        ClipListError,
        ExtractionInterrupted,
        ExtractLimits,
        extract_archives,
        load_clip_list,
    )

    results: list = []
    try:
        limits = ExtractLimits(
            expand_ratio=DEFAULT_EXPAND_RATIO if args.max_expand_ratio is None else args.max_expand_ratio,
            max_bytes=args.max_bytes,
            max_members=DEFAULT_MAX_MEMBERS if args.max_members is None else args.max_members,
        )
        entries = load_clip_list(args.clips)
        with _bar(len(entries), "verifying and extracting", args.no_progress) as bar:

            def done(result: object) -> None:
                results.append(result)
                bar.update(1)

            extract_archives(args.archives, entries, args.out, progress=done, limits=limits)
    except (ClipListError, ValueError) as exc:
        print(f"moedrive data extract: error: {exc}", file=sys.stderr)
        return 2
    except (ExtractionInterrupted, KeyboardInterrupt) as exc:
        what = "Ctrl-C" if isinstance(exc, KeyboardInterrupt) else str(exc)
        print(
            f"moedrive data extract: stopped ({what}) after {len(results)} archive(s); the unfinished clip's "
            f"temp folder was removed, finished clips stay in {args.out} (a re-run skips them)",
            file=sys.stderr,
        )
        return 130 if isinstance(exc, KeyboardInterrupt) else 128 + exc.signum
    counts = {s: sum(r.status == s for r in results) for s in ("extracted", "present", "refused", "failed")}
    for result in results:
        if result.status in ("refused", "failed"):
            print(result.line(), file=sys.stderr)
    print(
        f"extracted {counts['extracted']}, already present {counts['present']}, not verified "
        f"{counts['refused']}, failed {counts['failed']} (of {len(results)} listed) into {args.out}"
    )
    return 1 if counts["refused"] or counts["failed"] else 0


MAX_CACHE_SIDE = 8192
"""The largest side of a cached frame (Bench2Drive's source frames are 1600x900)."""


def _index_value_problem(args: argparse.Namespace) -> str | None:
    """What is wrong with a ``data index`` option value (``None``: nothing), checked before any work."""
    camera = args.camera
    if not camera or camera in (".", "..") or "/" in camera or "\\" in camera or "\0" in camera:
        return f"--camera must be a camera folder name (e.g. rgb_front) or tcp_three, got {camera!r}"
    height, width = args.image_size
    if not (1 <= height <= MAX_CACHE_SIDE and 1 <= width <= MAX_CACHE_SIDE):
        return f"--image-size H W must be 1..{MAX_CACHE_SIDE} each, got {height} {width}"
    if args.crop is not None:
        top, bottom, left, right = args.crop
        if not (0 <= top < bottom and 0 <= left < right):
            return (
                "--crop TOP BOTTOM LEFT RIGHT must satisfy 0 <= TOP < BOTTOM and 0 <= LEFT < RIGHT, got "
                f"{top} {bottom} {left} {right}"
            )
    if args.measure < 0:
        return f"--measure must be >= 0, got {args.measure}"
    if args.workers < 0:
        return f"--workers must be >= 0, got {args.workers}"
    if not 1 <= args.cache_quality <= 100:
        return f"--cache-quality must be 1..100, got {args.cache_quality}"
    return None


def _index(args: argparse.Namespace) -> int:
    from concurrent.futures.process import BrokenProcessPool

    problem = _index_value_problem(args)
    if problem is not None:
        print(f"moedrive data index: error: {problem}", file=sys.stderr)
        return 2
    options = ScanOptions(
        camera=args.camera,
        teacher=not args.no_teacher,
        scenario_table=args.scenario_table,
        nan_heading=args.nan_heading,
    )
    out = args.out if args.out is not None else args.root
    start = time.perf_counter()
    try:
        index, summary = build_index(
            args.root,
            out,
            options,
            strict=args.strict,
            workers=args.workers,
            progress=False if args.no_progress else None,
            cache_size=tuple(args.image_size) if args.cache else None,
            cache_crop=tuple(args.crop) if args.crop else None,
            val_clips=args.val_clips,
            cache_dir=args.cache_dir,
            cache_format=args.cache_format,
            cache_quality=args.cache_quality,
        )
    except ClipError as exc:
        print(f"moedrive data index: error (--strict): {exc}", file=sys.stderr)
        return 1
    except (ConfigError, ValueError) as exc:
        print(f"moedrive data index: error: {exc}", file=sys.stderr)
        return 2
    except PermissionError as exc:
        print(f"moedrive data index: error: cannot read {exc.filename}: permission denied", file=sys.stderr)
        return 2
    except BrokenProcessPool:
        print(
            f"moedrive data index: error: a scan worker process died (killed, or out of memory) while scanning "
            f"{args.root}; the index was not written; re-run with fewer --workers (0 scans in this process)",
            file=sys.stderr,
        )
        return 1
    seconds = time.perf_counter() - start
    print(format_table(summary))
    print(f"index: {index.directory} ({index.n_samples} samples, {len(index.clips)} clips)")
    print(f"summary: {os.path.join(out, SUMMARY_FILENAME)}")
    if args.cache:
        _report_cache(args, index, seconds)
    return 0


def _report_cache(args: argparse.Namespace, index: object, seconds: float) -> None:
    """Print the cache's place, size against the source JPEGs, build time and read speed."""
    from moedrive.data.bench2drive.cache import cache_directory
    from moedrive.data.bench2drive.cache_report import cache_read_report

    directory = cache_directory(
        index.index_dir,  # type: ignore[attr-defined]
        args.camera,
        args.image_size,
        args.crop,
        root=index.meta.get("root"),  # type: ignore[attr-defined]
        cache_dir=args.cache_dir,
    )
    lines = cache_read_report(
        directory, args.root, args.out, args.measure, build_seconds=seconds, cache_dir=args.cache_dir
    )
    for line in lines:
        print(line)


def main(argv: list[str]) -> int:
    """Entry point of ``moedrive data ...`` (``argv`` is what follows ``data``); returns the exit status."""
    try:
        args = _parser().parse_args(argv)
    except SystemExit as exc:  # argparse: usage errors (2) and --help (0)
        return int(exc.code or 0)
    if args.command == "index":
        return _index(args)
    if args.command == "verify":
        return _verify(args)
    if args.command == "extract":
        return _extract(args)
    return 2  # pragma: no cover - argparse rejects other commands


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

"""Clip and sample counts per GEMINUS subset and split (``index_summary.json``) and their printed table.

A clip that belongs to two subsets (a TrafficSign type that is also Merging or EmergencyBrake) counts in both,
so the per-subset counts add up to more than the number of clips: on the official split 1213 train entries
over 950 clips and 64 validation entries over 50 clips. Every indexed clip is counted, including one too short
to give a sample (``21 <= length < 26``, listed under ``empty_clips``); skipped clips are listed with their
reason.
"""

from __future__ import annotations

import json
import os
from collections import Counter
from pathlib import Path
from typing import Any

from moedrive.data.bench2drive.clips import CLIP_SPLITS, SUMMARY_FILENAME, split_of
from moedrive.data.bench2drive.stored import StoredIndex
from moedrive.runs import atomic_write_text
from moedrive.subsets import SUBSET_TITLES, SUBSETS


def summarize(index: StoredIndex, val_names: frozenset[str], val_source: str) -> dict[str, Any]:
    """The ``index_summary.json`` payload of an index under a validation list."""
    clips = {split: dict.fromkeys(SUBSETS, 0) for split in CLIP_SPLITS}
    samples = {split: dict.fromkeys(SUBSETS, 0) for split in CLIP_SPLITS}
    totals = {split: {"clips": 0, "entries": 0, "samples": 0} for split in CLIP_SPLITS}
    for record in index.clips:
        split = split_of(record.name, val_names)
        totals[split]["clips"] += 1
        totals[split]["samples"] += record.n_samples
        for subset in record.subsets:
            clips[split][SUBSETS[subset]] += 1
            samples[split][SUBSETS[subset]] += record.n_samples
            totals[split]["entries"] += 1
    indexed = {r.name for r in index.clips}
    return {
        "clips": clips,
        "samples": samples,
        "skipped": index.meta["skipped"],
        "empty_clips": [r.name for r in index.clips if r.n_samples == 0],
        "totals": totals,
        "val_clips": {"source": val_source, "listed": len(val_names), "indexed": len(val_names & indexed)},
        "zeroed_headings": index.meta["zeroed_headings"],
        "nan_heading": {
            "clips": len(index.meta["zeroed_headings"]),
            "frames": sum(len(z["frames"]) for z in index.meta["zeroed_headings"]),
        },
        "skipped_by_reason": dict(sorted(Counter(e["reason"] for e in index.meta["skipped"]).items())),
        "options": index.meta["options"],
        "root": index.meta["root"],
    }


def write_summary(index_dir: str | os.PathLike[str], summary: dict[str, Any]) -> Path:
    """Write ``index_summary.json`` atomically (temp file in the same folder, fsync, rename)."""
    return atomic_write_text(Path(index_dir) / SUMMARY_FILENAME, json.dumps(summary, indent=1))


def format_table(summary: dict[str, Any]) -> str:
    """A plain-text table of the summary (what ``moedrive data index`` prints)."""
    header = f"{'subset':<24}{'train clips':>12}{'val clips':>11}{'train samples':>15}{'val samples':>13}"
    lines = [header, "-" * len(header)]
    for subset in SUBSETS:
        c, s = summary["clips"], summary["samples"]
        lines.append(
            f"{SUBSET_TITLES[subset]:<24}{c['train'][subset]:>12}{c['val'][subset]:>11}"
            f"{s['train'][subset]:>15}{s['val'][subset]:>13}"
        )
    t = summary["totals"]
    lines.append("-" * len(header))
    lines.append(f"{'entries (multi-label)':<24}{t['train']['entries']:>12}{t['val']['entries']:>11}")
    lines.append(
        f"{'clips / samples':<24}{t['train']['clips']:>12}{t['val']['clips']:>11}"
        f"{t['train']['samples']:>15}{t['val']['samples']:>13}"
    )
    val = summary["val_clips"]
    lines.append(
        f"validation list: {val['source']} ({val['indexed']} of {val['listed']} listed clips indexed)"
    )
    skipped = summary["skipped"]
    if skipped:
        reasons = Counter(entry["reason"] for entry in skipped)
        lines.append(
            f"skipped {len(skipped)} clips: " + ", ".join(f"{r} {n}" for r, n in sorted(reasons.items()))
        )
        lines.extend(
            f"  {e['clip']}: {e['reason']}: {e['detail']}" + (f" [{e['file']}]" if "file" in e else "")
            for e in skipped
        )
    else:
        lines.append("skipped 0 clips")
    if summary["empty_clips"]:
        lines.append(f"{len(summary['empty_clips'])} indexed clips give no sample (21 <= length < 26)")
    zeroed = summary["zeroed_headings"]
    if zeroed:
        frames = sum(len(z["frames"]) for z in zeroed)
        lines.append(
            f"NaN heading treated as 0 at {frames} sample frames in {len(zeroed)} clips (nan_heading=zero, "
            "as TCP's loader; --strict refuses them)"
        )
    return "\n".join(lines)

"""``moedrive study --scales 1,3,9``: the study at several training-set sizes, and its gap per scale.

Scale ``s`` records ``s`` times the default training clips per scenario type (the validation clips stay
``--val-routes-per-type``) and lets ``s`` times ``--max-samples`` of them into the fit; the budget rule
(:mod:`moedrive.study.budget`: each scale chooses its variants' epochs on the calibration routes, with the
``--budget-seeds`` among its seeds, else its first seed), recipe, held-out routes and the statistics are the
study's own. Scale 1 is the study itself, in ``<out>`` with every stage (so a finished ``make study`` is reused
whole: ``moedrive study --scales 1,3`` after it trains only the 3x models); scale ``s`` > 1 is a whole study in
``<out>/scale-<s>x`` (it resumes like one: finished fits and complete results files are reused), without the
extra taus and forced rows (one-scale diagnoses), the reference policies driven only at the first scale (they do
not depend on the training data).
``--scale-seeds 9:0,1`` runs a large scale with fewer seeds; the table says which seeds each scale had.

The summary, ``<out>/scales.json`` / ``scales.md`` / ``gap_vs_scale.png``, gives per scale the DS of every
variant and the two pre-registered questions of the study with its intervals: GEMINUS - SingleExpert (the
paper's headline) and the scenario-routed contrast (GEMINUS + ScenarioMoE) / 2 - (SingleExpert + VanillaMoE) / 2.
Does the gap close as the scene experts get data, as the paper's setting (a few thousand clips) implies?
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from moedrive.study.plan import estimate_minutes
from moedrive.study.training import fail

#: the two contrasts of every study report that the scale table follows, in print order
SCALE_CONTRASTS = ("geminus-single_expert", "scenario_routed")


def parse_scales(text: str) -> list[int]:
    """``"1,3,9"`` -> ``[1, 3, 9]`` (integers >= 1, increasing, no repeats)."""
    try:
        scales = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise fail(f"--scales {text!r}: expected comma-separated integers, e.g. 1,3,9") from None
    if not scales or any(s < 1 for s in scales) or scales != sorted(set(scales)):
        raise fail(f"--scales {text!r}: integers >= 1, increasing, each once (e.g. 1,3,9)")
    return scales


def parse_scale_seeds(specs: Sequence[str], scales: Sequence[int]) -> dict[int, list[int]]:
    """``["9:0,1"]`` -> ``{9: [0, 1]}``: the seeds of a scale that runs with fewer than ``--seeds``."""
    out: dict[int, list[int]] = {}
    for spec in specs:
        scale, sep, seeds = spec.partition(":")
        try:
            key, values = int(scale), [int(x) for x in seeds.split(",") if x.strip()]
        except ValueError:
            key, values = -1, []
        if not sep or not values or len(set(values)) != len(values):
            raise fail(f"--scale-seeds {spec!r}: expected SCALE:SEEDS, e.g. 9:0,1")
        if key not in scales:
            raise fail(f"--scale-seeds {spec!r}: scale {key} is not among --scales {list(scales)}")
        out[key] = values
    return out


def scale_dir(out: str | Path, scale: int) -> Path:
    """Where a scale's study lives: scale 1 is the study itself (``out``), scale ``s`` is ``out/scale-<s>x``."""
    return Path(out) if scale == 1 else Path(out) / f"scale-{scale}x"


def scale_args(args: argparse.Namespace, scale: int, first: bool) -> argparse.Namespace:
    """The study settings of one scale (see the module docstring)."""
    sub = argparse.Namespace(**vars(args))
    sub.scales = None
    sub.seed_list = list(args.scale_seed_map.get(scale, args.seed_list))
    budget_seeds = getattr(args, "budget_seed_list", None)
    if budget_seeds is not None:  # each scale chooses its own budget, with the budget seeds it trains
        sub.budget_seed_list = [s for s in budget_seeds if s in sub.seed_list] or sub.seed_list[:1]
    if (
        scale == 1
    ):  # the study itself, every stage as without --scales: a finished `make study` is reused whole
        sub.tau_seed_list = [s for s in args.tau_seed_list if s in sub.seed_list] or list(sub.seed_list)
        sub.forced_seed_list = [s for s in args.forced_seed_list if s in sub.seed_list]
        return sub
    val = args.val_routes_per_type
    sub.train_routes_per_type = val + scale * (args.train_routes_per_type - val)
    sub.max_samples = scale * args.max_samples
    sub.tau_list, sub.tau_seed_list, sub.forced_seed_list = [], list(sub.seed_list), []
    sub.no_references = args.no_references or not first
    sub.out = str(scale_dir(args.out, scale))
    if sub.first_index < 2 * (sub.train_routes_per_type + val):
        raise fail(
            f"--scales: scale {scale} records {sub.train_routes_per_type} clips per type, which overlaps the "
            f"held-out routes from --first-index {sub.first_index}"
        )
    return sub


def scale_plan(args: argparse.Namespace) -> list[dict[str, Any]]:
    """Per scale: clips per type, sample cap, seeds, fits and the time estimate (minutes, idle machine)."""
    rows = []
    for i, scale in enumerate(args.scale_list):
        sub = scale_args(args, scale, first=i == 0)
        est = estimate_minutes(sub)
        rows.append(
            {
                "scale": scale,
                "train_clips_per_type": sub.train_routes_per_type - sub.val_routes_per_type,
                "max_samples": sub.max_samples,
                "seeds": sub.seed_list,
                "fits": len(sub.variant_list) * len(sub.seed_list),
                "estimate_min": est,
            }
        )
    return rows


def print_scale_plan(rows: Sequence[Mapping[str, Any]]) -> None:
    total = sum(sum(r["estimate_min"].values()) for r in rows)
    print(
        f"[study --scales] {len(rows)} scales, estimate on an idle machine ~{total:.0f} min in all:",
        flush=True,
    )
    for r in rows:
        est = r["estimate_min"]
        print(
            f"  {r['scale']}x: {r['train_clips_per_type']} training clips per type, up to {r['max_samples']} "
            f"samples, seeds {','.join(map(str, r['seeds']))} ({r['fits']} fits): train ~{est['train']:.0f} min, "
            f"closed loop ~{est['closed loop']:.0f} min",
            flush=True,
        )


def run_scales(args: argparse.Namespace, run_study: Callable[[argparse.Namespace], int]) -> int:
    """Every scale's study (``run_study``), then the summary; stops at the first scale that fails."""
    rows = scale_plan(args)
    print_scale_plan(rows)
    if args.plan:
        return 0
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    for i, scale in enumerate(args.scale_list):
        sub = scale_args(args, scale, first=i == 0)
        print(f"\n[study --scales] scale {scale}x -> {sub.out}", flush=True)
        t = time.perf_counter()
        rc = run_study(sub)
        rows[i]["minutes"] = (time.perf_counter() - t) / 60
        if rc != 0:
            print(
                f"moedrive study: error: scale {scale}x ended with exit {rc}; the scales after it did not run",
                file=sys.stderr,
            )
            return rc
    summary = scale_summary(out, rows, minutes=(time.perf_counter() - start) / 60)
    path = write_scales(out, summary)
    print(f"\n[moedrive] scales report: {path}", flush=True)
    return 0


def scale_summary(out: Path, rows: Sequence[Mapping[str, Any]], minutes: float) -> dict[str, Any]:
    """``scales.json``: per scale its settings, each variant's DS and the followed contrasts (from its
    ``report.json``: the study's mixed model, intervals and Holm-adjusted p)."""
    scales = []
    for row in rows:
        path = scale_dir(out, row["scale"]) / "report.json"
        try:
            report = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise fail(f"--scales: cannot read {path} ({exc})") from None
        keep = ("mean", "lo", "hi", "df", "p", "p_holm", "significant")
        scales.append(
            {
                **{k: v for k, v in row.items() if k != "estimate_min"},
                "estimate_min": sum(row["estimate_min"].values()),
                "train_clips": report["settings"].get("train_clips"),
                "variants": {
                    v: {k: entry["driving_score"][k] for k in ("mean", "lo", "hi")}
                    for v, entry in report["variants"].items()
                },
                "contrasts": {
                    name: {k: report["contrasts"][name][k] for k in keep}
                    for name in SCALE_CONTRASTS
                    if name in report.get("contrasts", {})
                },
            }
        )
    return {"scales": scales, "minutes": minutes}


def scales_markdown(summary: Mapping[str, Any]) -> str:
    """The per-scale table: settings, each variant's DS and the two contrasts with 95% intervals."""
    from moedrive.study.markdown import ci

    rows = summary["scales"]
    variants = list(rows[0]["variants"]) if rows else []
    head = ["scale", "clips / type", "samples", "seeds", *variants, *SCALE_CONTRASTS, "minutes"]
    lines = [
        "# DS against the training-set size (`moedrive study --scales`)",
        "",
        "Each scale is a whole study (scale 1: the study's own report, scale s: `scale-<s>x/`); DS mean [95% CI] "
        "over seeds and the "
        "held-out routes; each contrast with its Holm-adjusted p (the study's mixed model, docs/study.md).",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * 4 + "---:|" * (len(head) - 4),
    ]
    for r in rows:
        cells = [f"{r['scale']}x", str(r["train_clips_per_type"]), str(r["max_samples"])]
        cells.append(",".join(map(str, r["seeds"])))
        cells += [ci(r["variants"][v]) for v in variants]
        for name in SCALE_CONTRASTS:
            c = r["contrasts"].get(name)
            cells.append("-" if c is None else f"{ci(c, signed=True)}, p_holm {c['p_holm']:.2g}")
        cells.append(f"{r.get('minutes', float('nan')):.1f}")
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", f"All scales: {summary['minutes']:.1f} min of wall time in this run.", ""]
    return "\n".join(lines)


def write_scales(out: Path, summary: Mapping[str, Any]) -> Path:
    """``scales.json``, ``scales.md`` and ``gap_vs_scale.png`` in ``out``; returns the Markdown path."""
    from moedrive.runs import write_json
    from moedrive.study.plots import plot_scales

    write_json(out / "scales.json", summary)
    plot_scales(summary, SCALE_CONTRASTS, out / "gap_vs_scale.png")
    path = out / "scales.md"
    path.write_text(scales_markdown(summary))
    return path

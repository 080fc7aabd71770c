"""The benchmark's table and targets as text: the console table, the target lines, and Markdown (what
docs/performance.md shows). Shared by ``moedrive bench`` and ``moedrive bench --device cuda``."""

from __future__ import annotations

import math
from typing import Any

from moedrive.bench.machine import machine_line
from moedrive.bench.rows import Row


def _fmt(value: float | None, digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    if abs(value) >= 100:
        return f"{value:.1f}"
    return f"{value:.{digits}g}" if abs(value) < 1 else f"{value:.{digits + 1}g}"


def format_table(rows: list[Row]) -> str:
    header = ["suite", "setup", "batch", "case", "value", "baseline", "unit", "ratio", "spread", "note"]
    lines = [
        [
            r.suite,
            r.setup,
            "-" if r.batch is None else str(r.batch),
            f"{r.case} vs {r.baseline}",
            _fmt(r.value),
            _fmt(r.baseline_value),
            r.unit,
            f"{r.ratio:.3f}",
            "-" if r.spread is None else f"{100 * r.spread:.0f}%",
            r.note,
        ]
        for r in rows
    ]
    widths = [
        max(len(h), *(len(line[i]) for line in lines)) if lines else len(h) for i, h in enumerate(header)
    ]
    out = [
        "  ".join(h.ljust(w) for h, w in zip(header, widths)).rstrip(),
        "  ".join("-" * w for w in widths),
    ]
    out += ["  ".join(c.ljust(w) for c, w in zip(line, widths)).rstrip() for line in lines]
    return "\n".join(out)


def format_targets(targets: dict[str, dict[str, Any]], quick: bool) -> str:
    lines = []
    for key, t in targets.items():
        verdict = "n/a " if t["pass"] is None else ("PASS" if t["pass"] else "MISS")
        ratio = "-" if t["ratio"] is None else f"{t['ratio']:.3f}"
        lines.append(f"  {verdict}  {key:<38} {ratio:>7}  (target {t['target']})  {t['title']}")
    if quick:
        lines.append("  (--quick: toy sizes and single rounds; these ratios are not the benchmark's)")
    return "\n".join(lines)


def format_markdown(rows: list[Row], targets: dict[str, dict[str, Any]], machine: dict[str, Any]) -> str:
    """The table and the targets as Markdown (what docs/performance.md shows)."""
    lines = [
        f"Machine: {machine_line(machine)}; clock: {machine.get('clock', 'wall')}.",
        "",
        "| suite | setup | batch | case vs baseline | value | baseline | unit | ratio | spread | note |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        spread = "-" if r.spread is None else f"{100 * r.spread:.0f}%"
        batch = "-" if r.batch is None else str(r.batch)
        lines.append(
            f"| {r.suite} | {r.setup} | {batch} | {r.case} vs {r.baseline} | {_fmt(r.value)} | "
            f"{_fmt(r.baseline_value)} | {r.unit} | {r.ratio:.3f} | {spread} | {r.note} |"
        )
    lines += ["", "| target | ratio | bound | verdict |", "|---|---|---|---|"]
    for key, t in targets.items():
        verdict = "n/a" if t["pass"] is None else ("PASS" if t["pass"] else "MISS")
        ratio = "-" if t["ratio"] is None else f"{t['ratio']:.3f}"
        lines.append(f"| `{key}` | {ratio} | {t['target']} | {verdict} |")
    return "\n".join(lines) + "\n"

"""``moedrive bench [--out FILE] [--quick] [--full] [--suites a,b] [--threads N] [--device cuda]``: the benchmarks.

Everything runs in this one process and every figure is a ratio against a baseline measured in the same run,
interleaved with it round by round (see :mod:`moedrive.bench.timing`), so the numbers mean something on a shared
or loaded machine. The table, the machine description and the target ratios are printed; ``--out`` also writes
them as JSON, the target ratios under their own top-level keys (:data:`TARGETS`).

The default mode takes about four minutes on two (loaded) CPU cores, and each suite has a time budget
(:data:`SUITE_BUDGET_S`) that keeps it under ten; ``--quick`` (seconds, for a smoke test) runs every
suite at toy sizes: its ratios are only indicative. ``--full`` measures the paper config at batch 96 end to end
(about 90 s per ResNet-34 forward on two cores) instead of composing it from the shared backbone's time.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import traceback
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from moedrive.bench.machine import describe_machine, load_average, machine_line, under_load
from moedrive.bench.suites import DEFAULT_SUITES, SUITES, Row, Settings

SUITE_BUDGET_S: dict[str, float] = {
    "inference": 200.0,
    "head": 50.0,
    "train": 120.0,
    "loader": 80.0,
    "tau_sweep": 60.0,
    "dispatch": 200.0,
    "startup": 60.0,
    "cache": 150.0,
    "closed_loop": 60.0,
}
"""Seconds after which a suite does only its minimum rounds (keeps the default run under 10 minutes on a loaded
2-core machine; suites usually finish well before)."""


@dataclass(frozen=True)
class Target:
    suite: str
    setup: str | None
    batch: int | None
    case: str
    op: str  # "<=" or ">="
    bound: float
    title: str
    metric: str = "ratio"
    """The row field compared with ``bound``: ``ratio``, or ``value`` for an absolute figure (MB, a count)."""

    def find(self, rows: list[Row]) -> Row | None:
        for row in rows:
            if row.suite != self.suite or row.case != self.case:
                continue
            if self.setup is not None and row.setup.split()[0] != self.setup:
                continue
            if self.batch is not None and row.batch != self.batch:
                continue
            return row
        return None

    def holds(self, ratio: float) -> bool:
        return ratio <= self.bound if self.op == "<=" else ratio >= self.bound


TARGETS: dict[str, Target] = {
    "geminus_vs_single_latency_b1": Target(
        "inference",
        "paper",
        1,
        "geminus",
        "<=",
        1.05,
        "GEMINUS / SingleExpert latency, batch 1, paper config",
    ),
    "geminus_vs_single_latency_b1_small": Target(
        "inference", "embedded", 1, "geminus", "<=", 1.15, "GEMINUS / SingleExpert latency, batch 1, embedded"
    ),
    "head_vs_gru_latency_b1": Target(
        "head",
        None,
        1,
        "geminus",
        "<=",
        1.5,
        "GEMINUS head (router + chosen expert) / one GRU decoder, batch 1",
    ),
    "geminus_vs_single_train_throughput": Target(
        "train", None, None, "geminus", ">=", 0.85, "GEMINUS / SingleExpert training samples/s, embedded"
    ),
    "loader_vs_decode_bound": Target(
        "loader", None, None, "loader", ">=", 0.85, "Bench2Drive loader / JPEG decode+resize bound, samples/s"
    ),
    "tau_sweep_vs_one_pass": Target(
        "tau_sweep",
        None,
        None,
        "sweep_11",
        "<=",
        1.3,
        "tau sweep (1 pass + 11 thresholds) / one evaluation pass",
    ),
    "startup_peak_rss_mb": Target(
        "startup",
        None,
        None,
        "max",
        "<=",
        150.0,
        "largest peak RSS (MB) of --help, data index, b2d-score",
        "value",
    ),
    "startup_torch_imported": Target(
        "startup",
        None,
        None,
        "torch imported",
        "<=",
        0.0,
        "of those 3 commands, how many import torch",
        "value",
    ),
    "cache_bytes_vs_jpeg_bytes": Target(
        "cache", None, None, "bytes", "<=", 1.0, "frame cache bytes / source JPEG bytes, per sample"
    ),
    "cache_loader_vs_decode_bound": Target(
        "cache",
        None,
        None,
        "loader",
        ">=",
        0.85,
        "loader from the cache / its format's decode bound, samples/s",
    ),
    "cache_worker_rss_mb": Target(
        "cache",
        None,
        None,
        "worker_rss",
        "<=",
        500.0,
        "peak RSS (MB) of one loader worker's job, 256x900",
        "value",
    ),
    "simulator_vs_planner_per_frame": Target(
        "closed_loop",
        None,
        1,
        "simulator",
        "<=",
        1.0,
        "embedded simulator (render + physics) / GEMINUS planner forward, ms per closed-loop frame",
    ),
}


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


def evaluate_targets(rows: list[Row]) -> dict[str, dict[str, Any]]:
    results = {}
    for key, target in TARGETS.items():
        row = target.find(rows)
        ratio = None if row is None else float(getattr(row, target.metric))
        results[key] = {
            "ratio": ratio,
            "target": f"{target.op} {target.bound}",
            "pass": None if ratio is None else target.holds(ratio),
            "title": target.title,
        }
    return results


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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="moedrive bench", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, help="write the table, machine and target ratios as JSON")
    parser.add_argument("--markdown", type=Path, help="also write the table and targets as Markdown")
    parser.add_argument("--quick", action="store_true", help="toy sizes, single rounds (a smoke test)")
    parser.add_argument("--full", action="store_true", help="paper config at batch 96 end to end (very slow)")
    parser.add_argument(
        "--suites",
        default=",".join(DEFAULT_SUITES),
        help=f"comma-separated, from {','.join(SUITES)} (default: {','.join(DEFAULT_SUITES)})",
    )
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    parser.add_argument(
        "--clock",
        choices=("auto", "wall", "cpu"),
        default="auto",
        help="wall: elapsed time; cpu: CPU time of the benchmarking thread with one torch thread (robust on a "
        "shared machine); auto: cpu when the machine is already loaded at start (and --threads is not > 1), else wall",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--device",
        choices=("cpu", "cuda"),
        default="cpu",
        help="cuda: absolute images/s and latency on one GPU, paper config (moedrive.bench.gpu)",
    )
    args, _ = parser.parse_known_args(argv)
    if args.device == "cuda":
        from moedrive.bench.gpu import main as gpu_main

        return gpu_main(list(sys.argv[1:] if argv is None else argv))
    args = parser.parse_args(argv)

    suites = [s.strip() for s in args.suites.split(",") if s.strip()]
    unknown = [s for s in suites if s not in SUITES]
    if unknown:
        parser.error(f"unknown suite(s) {unknown}; choose from {list(SUITES)}")
    clock = args.clock
    if clock == "auto":
        busy = under_load(load_average(), describe_machine()["usable_cores"])
        clock = "cpu" if busy and not (args.threads and args.threads > 1) else "wall"
    if clock == "cpu":
        if args.threads and args.threads != 1:
            parser.error("--clock cpu measures the benchmarking thread's CPU time: it needs --threads 1")
        args.threads = 1
    if args.threads:
        torch.set_num_threads(args.threads)
    settings = Settings.quick_settings(args.seed) if args.quick else Settings(seed=args.seed)
    settings.full = bool(args.full)
    settings.clock = clock
    warnings.filterwarnings("ignore", category=UserWarning)

    start = time.perf_counter()

    def log(message: str) -> None:
        print(f"[bench {time.perf_counter() - start:6.1f}s] {message}", flush=True)

    machine = describe_machine()
    machine["clock"] = clock
    log(f"machine: {machine_line(machine)}")
    if clock == "cpu":
        log(
            "clock: CPU time of this thread, 1 torch thread (the machine is loaded: wall time would measure the "
            "other jobs). The loader suite is wall time (worker processes)."
        )
    else:
        log("clock: wall time")
    rows: list[Row] = []
    failures: dict[str, str] = {}
    suite_info: dict[str, Any] = {}
    budget = SUITE_BUDGET_S if not settings.quick else {}
    for name in suites:
        t0 = time.perf_counter()
        settings.deadline = t0 + budget[name] if name in budget and not settings.full else None
        load_before = load_average()
        log(f"suite {name} ...")
        try:
            new = SUITES[name](settings, log)
        except Exception as exc:  # report and go on: the other suites still mean something
            failures[name] = f"{type(exc).__name__}: {exc}"
            log(f"suite {name} FAILED: {failures[name]}")
            traceback.print_exc()
            continue
        rows += new
        suite_info[name] = {
            "seconds": round(time.perf_counter() - t0, 1),
            "load_average_before": load_before,
            "load_average_after": load_average(),
            "under_load": under_load(load_before, machine["usable_cores"])
            or under_load(load_average(), machine["usable_cores"]),
        }
        log(f"suite {name} done in {suite_info[name]['seconds']:.1f}s")
    machine["load_average_end"] = load_average()

    targets = evaluate_targets(rows)
    print()
    print(f"Machine: {machine_line(machine)}; clock: {clock}")
    print()
    print(format_table(rows))
    print()
    print("Targets:")
    print(format_targets(targets, settings.quick))
    if failures:
        print("\nFailed suites: " + "; ".join(f"{k}: {v}" for k, v in failures.items()))
    total = time.perf_counter() - start
    print(f"\nTotal {total:.0f} s.")

    if args.markdown:
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        args.markdown.write_text(format_markdown(rows, targets, machine))
        log(f"wrote {args.markdown}")
    if args.out:
        report: dict[str, Any] = {
            "machine": machine,
            "settings": {k: v for k, v in vars(settings).items() if k != "deadline"},
            "suites": suite_info,
            "failures": failures,
            "seconds": round(total, 1),
            "table": [r.to_dict() for r in rows],
            "targets": targets,
        }
        report.update({key: t["ratio"] for key, t in targets.items()})
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=2, default=str) + "\n")
        log(f"wrote {args.out}")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())

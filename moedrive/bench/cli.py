"""``moedrive bench [--out FILE] [--quick] [--full] [--suites a,b] [--threads N] [--device cuda]``: the benchmarks.

Everything runs in this one process and every figure is a ratio against a baseline measured in the same run,
interleaved with it round by round (see :mod:`moedrive.bench.timing`), so the numbers mean something on a shared
or loaded machine. The table, the machine description and the target ratios are printed; ``--out`` also writes
them as JSON, the target ratios under their own top-level keys (:data:`~moedrive.bench.suite_table.TARGETS`).

The default mode takes about four minutes on two (loaded) CPU cores, and each suite has a time budget
(:data:`~moedrive.bench.suite_table.SUITE_BUDGET_S`) that keeps it under ten; ``--quick`` (seconds, for a smoke
test) runs every suite at toy sizes: its ratios are only indicative. ``--full`` measures the paper config at batch 96 end to end
(about 90 s per ResNet-34 forward on two cores) instead of composing it from the shared backbone's time.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import traceback
import warnings
from pathlib import Path
from typing import Any

import torch

from moedrive.bench.formatting import format_markdown, format_table, format_targets
from moedrive.bench.machine import describe_machine, load_average, machine_line, under_load
from moedrive.bench.rows import Log, Row, Settings
from moedrive.bench.suite_table import DEFAULT_SUITES, SUITE_BUDGET_S, SUITES, evaluate_targets


def _parser() -> argparse.ArgumentParser:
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
    return parser


def _choose_clock(parser: argparse.ArgumentParser, args: argparse.Namespace) -> str:
    """``--clock``, with ``auto`` decided by the machine's load; sets ``args.threads`` for the CPU clock."""
    clock = args.clock
    if clock == "auto":
        busy = under_load(load_average(), describe_machine()["usable_cores"])
        clock = "cpu" if busy and not (args.threads and args.threads > 1) else "wall"
    if clock == "cpu":
        if args.threads and args.threads != 1:
            parser.error("--clock cpu measures the benchmarking thread's CPU time: it needs --threads 1")
        args.threads = 1
    return clock


def run_suites(
    suites: list[str], settings: Settings, log: Log, machine: dict[str, Any]
) -> tuple[list[Row], dict[str, str], dict[str, Any]]:
    """Every suite in turn, each under its time budget: the rows, the failed suites' errors, each suite's time
    and load. A failed suite is reported and the others still run."""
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
    return rows, failures, suite_info


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args, _ = parser.parse_known_args(argv)
    if args.device == "cuda":
        from moedrive.bench.gpu import main as gpu_main

        return gpu_main(list(sys.argv[1:] if argv is None else argv))
    args = parser.parse_args(argv)

    suites = [s.strip() for s in args.suites.split(",") if s.strip()]
    unknown = [s for s in suites if s not in SUITES]
    if unknown:
        parser.error(f"unknown suite(s) {unknown}; choose from {list(SUITES)}")
    clock = _choose_clock(parser, args)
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
    rows, failures, suite_info = run_suites(suites, settings, log, machine)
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

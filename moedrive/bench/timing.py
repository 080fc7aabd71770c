"""Interleaved timing: every case runs once per round, rounds repeat, medians are taken over rounds.

On a shared machine the load changes while a benchmark runs; running the cases of a comparison back to back in
each round (in a rotating order) and taking the median of per-round ratios cancels slow drifts that would bias a
case timed all at once before or after its baseline.

Two clocks: ``wall`` (``perf_counter``) and ``cpu`` (``thread_time``: CPU time of the calling thread). With one
intra-op thread every kernel runs on the calling thread, so its CPU time is the work done, whatever else the
machine runs; on a machine shared with other jobs that is the meaningful measure (wall time then mostly measures
how long the scheduler kept this process waiting).
"""

from __future__ import annotations

import gc
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

CLOCKS: dict[str, Callable[[], float]] = {"wall": time.perf_counter, "cpu": time.thread_time}


@dataclass
class Timings:
    """Seconds per call of each case, one entry per round (after warm-up)."""

    seconds: dict[str, list[float]] = field(default_factory=dict)

    @classmethod
    def from_rates(cls, results: dict[str, list[dict[str, Any]]]) -> Timings:
        """Seconds per sample from throughput results per round (``samples_per_cpu_s``, else ``samples_per_s``)."""
        return cls(
            {
                case: [1.0 / (r["samples_per_cpu_s"] or r["samples_per_s"]) for r in rounds]
                for case, rounds in results.items()
            }
        )

    def median(self, case: str) -> float:
        return statistics.median(self.seconds[case])

    def ratio(self, case: str, baseline: str) -> float:
        """Median over rounds of (case / baseline) within the round."""
        pairs = zip(self.seconds[case], self.seconds[baseline])
        return statistics.median(a / b for a, b in pairs)

    def spread(self, case: str) -> float:
        """Relative interquartile range of a case's rounds (a noise indicator)."""
        values = sorted(self.seconds[case])
        if len(values) < 4:
            return (values[-1] - values[0]) / statistics.median(values)
        q = statistics.quantiles(values, n=4)
        return (q[2] - q[0]) / statistics.median(values)


def interleaved(
    cases: dict[str, Callable[[], Any]],
    rounds: int,
    warmup: int = 1,
    inner: int = 1,
    on_round: Callable[[int], None] | None = None,
    clock: str = "wall",
    deadline: float | None = None,
    min_rounds: int = 3,
) -> Timings:
    """Time each zero-argument callable ``inner`` times per round for ``rounds`` rounds after ``warmup`` rounds.

    The order of the cases rotates from round to round so no case always runs first (cold caches) or last.
    Past ``deadline`` (a ``time.perf_counter()`` value) no new round starts once ``min_rounds`` are done: a
    loaded machine shortens the benchmark instead of stretching it.
    """
    now = CLOCKS[clock]
    names = list(cases)
    timings = Timings({name: [] for name in names})
    gc_was_enabled = gc.isenabled()
    gc.disable()  # a collection inside one timed call would land on whichever case triggered it
    try:
        for r in range(warmup + rounds):
            shift = r % len(names)
            for name in names[shift:] + names[:shift]:
                fn = cases[name]
                start = now()
                for _ in range(inner):
                    fn()
                elapsed = (now() - start) / inner
                if r >= warmup:
                    timings.seconds[name].append(elapsed)
            gc.collect()
            if on_round is not None:
                on_round(r)
            done = r + 1 - warmup
            if deadline is not None and done >= min(min_rounds, rounds) and time.perf_counter() > deadline:
                break
    finally:
        if gc_was_enabled:
            gc.enable()
    return timings

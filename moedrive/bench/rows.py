"""The benchmark's shared types: a suite's :data:`Log`, its table :class:`Row`, the run's :class:`Settings`, and
:func:`rows_vs_baseline`, the rows of every timed case against the baseline timed beside it."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

from moedrive.bench.setups import ABLATIONS, PAPER
from moedrive.bench.timing import Timings, interleaved

Log = Callable[[str], None]


@dataclass
class Row:
    """One line of the table. ``ratio`` is case / baseline of ``value`` (a latency or a throughput)."""

    suite: str
    setup: str
    batch: int | None
    case: str
    baseline: str
    value: float
    baseline_value: float
    unit: str
    ratio: float
    spread: float | None = None
    """Relative interquartile range of the case's rounds (noise)."""
    note: str = ""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class Settings:
    """Sizes and repeat counts; :meth:`quick` is the smoke-test size (ratios are then only indicative)."""

    quick: bool = False
    full: bool = False
    """Measure the paper config at batch 96 end to end (about 90 s per forward on 2 CPU cores) instead of composing it."""
    seed: int = 0
    ablations: tuple[str, ...] = ABLATIONS
    """Experiments compared (the baseline, SingleExpert, must be among them)."""
    big_batch: int = 96
    paper_image_size: tuple[int, int] = PAPER.image_size
    """The paper config's input size (``--quick`` shrinks it: its ratios are not the benchmark's)."""
    paper_b1_rounds: int = 15
    paper_b96_backbone_batch: int = 4
    paper_b96_backbone_rounds: int = 3
    b96_rounds: int = 9
    small_b1_rounds: int = 25
    small_b1_inner: int = 20
    head_b1_rounds: int = 31
    head_b1_inner: int = 50
    head_b96_rounds: int = 11
    train_batch: int = 96
    train_warmup: int = 2
    train_rounds: int = 9
    loader_clips: int = 12
    loader_source_size: tuple[int, int] = (900, 1600)
    loader_batch: int = 32
    loader_batches: int = 5
    loader_rounds: int = 7
    cache_clips: int = 8
    cache_source_size: tuple[int, int] = (900, 1600)
    cache_frames: int = 46
    """Annotations per generated cache clip (``cache_frames - 26`` samples each)."""
    cache_format_frames: int = 48
    cache_rounds: int = 15
    tau_samples: int = 480
    tau_batch: int = 96
    tau_rounds: int = 3
    warmup: int = 1
    clock: str = "wall"
    deadline: float | None = None
    """``time.perf_counter()`` after which the running suite does only the minimum rounds (set per suite)."""
    """``wall`` or ``cpu`` (thread CPU time; only meaningful with one torch thread). The loader is always wall."""

    @classmethod
    def quick_settings(cls, seed: int = 0) -> Settings:
        return cls(
            quick=True,
            seed=seed,
            ablations=("single_expert", "geminus"),
            big_batch=32,
            paper_image_size=(64, 224),
            paper_b1_rounds=1,
            paper_b96_backbone_batch=1,
            paper_b96_backbone_rounds=1,
            b96_rounds=1,
            small_b1_rounds=2,
            small_b1_inner=3,
            head_b1_rounds=3,
            head_b1_inner=5,
            head_b96_rounds=2,
            train_batch=16,
            train_warmup=1,
            train_rounds=1,
            loader_clips=2,
            loader_source_size=(225, 400),
            loader_batch=32,  # the batch size of the full run: per-batch costs weigh the same
            loader_batches=4,
            loader_rounds=3,
            cache_clips=2,
            cache_frames=30,
            cache_format_frames=6,
            cache_rounds=5,  # one short round is noise; five take ~3 s
            tau_samples=96,
            tau_batch=48,
            tau_rounds=1,
        )


def rows_vs_baseline(
    suite: str,
    setup: str,
    batch: int | None,
    timings: Timings,
    baseline: str,
    per: float,
    unit: str,
    throughput: bool = False,
    notes: dict[str, str] | None = None,
) -> list[Row]:
    """Rows for every case of ``timings`` against ``baseline``; ``per`` divides seconds (e.g. per frame)."""
    rows = []
    for case in timings.seconds:
        if case == baseline:
            continue
        if throughput:
            value = per / timings.median(case)
            base = per / timings.median(baseline)
            ratio = 1.0 / timings.ratio(case, baseline)
        else:
            value = 1e3 * timings.median(case) / per
            base = 1e3 * timings.median(baseline) / per
            ratio = timings.ratio(case, baseline)
        rows.append(
            Row(
                suite,
                setup,
                batch,
                case,
                baseline,
                value,
                base,
                unit,
                ratio,
                timings.spread(case),
                (notes or {}).get(case, ""),
            )
        )
    return rows


def progress(log: Log, what: str, total: int) -> Callable[[int], None]:
    def report(r: int) -> None:
        log(f"  {what}: round {r + 1}/{total}")

    return report


def timed(
    settings: Settings,
    cases: dict[str, Callable[[], Any]],
    rounds: int,
    inner: int = 1,
    *,
    warmup: int | None = None,
    log: Log | None = None,
    what: str = "",
) -> Timings:
    """:func:`~moedrive.bench.timing.interleaved` with the run's clock and deadline, after ``warmup`` rounds
    (``settings.warmup`` unless given); with ``log``, one line per round naming ``what``."""
    warm = settings.warmup if warmup is None else warmup
    report = progress(log, what, warm + rounds) if log is not None else None
    return interleaved(cases, rounds, warm, inner, report, clock=settings.clock, deadline=settings.deadline)

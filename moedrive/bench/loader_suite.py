"""``loader``: the Bench2Drive loader's samples/s vs decoding + resizing the same JPEGs alone, same workers.

:func:`loader_vs_decode` is the row both this suite and the ``cache`` suite report (a loader against its decode
bound, :func:`moedrive.bench.loader_timing.compare_loader_to_decode`)."""

from __future__ import annotations

import statistics
import tempfile
from typing import Any

from moedrive.bench.loader_timing import compare_loader_to_decode
from moedrive.bench.rows import Log, Row, Settings
from moedrive.bench.setups import PAPER
from moedrive.bench.timing import Timings


def loader_vs_decode(
    settings: Settings,
    log: Log,
    root: str,
    cfg: dict[str, Any],
    workers: int,
    *,
    rounds: int,
    suite: str,
    setup: str,
    describe: str,
    source: str = "jpeg",
) -> Row:
    """The loader against its decode bound on ``root`` (:func:`~moedrive.bench.loader_timing.
    compare_loader_to_decode`, ``rounds`` rounds of ``settings.loader_batches`` batches, ``workers``): the
    rates are samples per CPU-second of the producing processes (workers, or this one; wall time where no CPU
    time was read), the work done, which the scheduler of a shared machine does not change; the ratio is the
    median of per-round ratios, and the note adds ``describe``, the rounds and the wall-clock ratio."""
    results = compare_loader_to_decode(
        root,
        "train",
        workers,
        settings.loader_batch,
        settings.loader_batches,
        rounds,
        cfg=cfg,
        source=source,
        deadline=settings.deadline,
        log=log,
    )
    expected = "frame cache" if source == "cache" else "jpeg"
    assert all(r["source"] == expected for r in results["loader"]), results["loader"][0]
    timings = Timings.from_rates(results)
    wall = {case: [r["samples_per_s"] for r in rounds_] for case, rounds_ in results.items()}
    clock = "CPU time" if results["loader"][-1]["samples_per_cpu_s"] else "wall time"
    wall_ratio = statistics.median(a / b for a, b in zip(wall["loader"], wall["decode_bound"]))
    return Row(
        suite,
        setup,
        settings.loader_batch,
        "loader",
        "decode_bound",
        1.0 / timings.median("loader"),
        1.0 / timings.median("decode_bound"),
        "samples/CPU-s" if clock == "CPU time" else "samples/s",
        1.0 / timings.ratio("loader", "decode_bound"),
        timings.spread("loader"),
        f"{describe}; {clock}, {len(wall['loader'])} interleaved rounds; wall-clock ratio {wall_ratio:.2f} "
        f"({statistics.median(wall['loader']):.0f} vs {statistics.median(wall['decode_bound']):.0f} samples/s)",
    )


def loader_suite(settings: Settings, log: Log) -> list[Row]:
    """(d) Bench2Drive loader on generated clips vs decoding + resizing the same JPEGs, same worker count."""
    from moedrive.data.bench2drive.generator import write_dataset
    from moedrive.subsets import SCENARIO_TYPE_SUBSETS
    from moedrive.training.datamodule import auto_workers

    workers = auto_workers()
    n_frames = 40  # a clip of n frames has n - 26 samples
    with tempfile.TemporaryDirectory(prefix="moedrive-bench-") as root:
        types = sorted(SCENARIO_TYPE_SUBSETS)
        names = [
            f"{types[k % len(types)]}_Town05_Route{3000 + k}_Weather1" for k in range(settings.loader_clips)
        ]
        log(
            f"loader: writing {len(names)} generated clips ({settings.loader_source_size[0]}x{settings.loader_source_size[1]} JPEGs)"
        )
        write_dataset(
            root,
            names,
            link=True,
            n_frames=n_frames,
            image_size=settings.loader_source_size,
            image_frames=range(n_frames - 26),
        )
        describe = (
            f"{workers} worker(s), {settings.loader_source_size[0]}x{settings.loader_source_size[1]} JPEG -> "
            f"{PAPER.image_size[0]}x{PAPER.image_size[1]}, batch {settings.loader_batch}"
        )
        cfg = {"cache": False, "image_size": list(PAPER.image_size)}
        row = loader_vs_decode(
            settings, log, root, cfg, workers, rounds=settings.loader_rounds, suite="loader",
            setup="bench2drive generated", describe=describe,
        )  # fmt: skip
    return [row]

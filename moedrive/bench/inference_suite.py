"""``inference``: latency per frame of each ablation vs SingleExpert at batch 1 and 96, paper and embedded
configs (the paper config at batch 96 composed from the shared backbone's time unless ``--full``)."""

from __future__ import annotations

import contextlib
import dataclasses
import math

import torch
from torch import Tensor, nn

from moedrive.bench.rows import Log, Row, Settings, rows_vs_baseline, timed
from moedrive.bench.setups import (
    BASELINE,
    EMBEDDED,
    PAPER,
    Setup,
    build_policies,
    calibrate_router,
    image_feature_fixed,
    slice_batch,
    synthetic_batch,
    utilisation_note,
)
from moedrive.bench.timing import Timings
from moedrive.types import Batch


def inference_suite(settings: Settings, log: Log) -> list[Row]:
    """(a) latency per frame, each ablation vs SingleExpert; paper and embedded configs at batch 1 and 96."""
    rows: list[Row] = []
    big = settings.big_batch
    paper = dataclasses.replace(PAPER, image_size=tuple(settings.paper_image_size))
    for setup in (EMBEDDED, paper):
        log(f"inference: building the five ablations, {setup.label}")
        policies = build_policies(setup, settings.ablations, seed=settings.seed)
        batch = synthetic_batch(big, setup.image_size, seed=settings.seed, teacher=False)
        image_feature = None
        features: dict[str, Tensor] = {}
        with torch.inference_mode():
            if (
                setup.name == PAPER.name
            ):  # a batch of 96 through ResNet-34 costs ~90 s here: a few real frames, jittered
                k = max(settings.paper_b96_backbone_batch, 2)
                real = policies[BASELINE].image_encoder(batch["image"][:k])
                image_feature = _jitter_rows(real, big, settings.seed, nonnegative=False)
            for (
                name,
                p,
            ) in policies.items():  # each policy's own router input (F, or its shared join's output)
                with contextlib.ExitStack() as stack:
                    if image_feature is not None:
                        stack.enter_context(image_feature_fixed(p, image_feature))
                    features[name] = p.encode(batch)[0]
        for name, policy in policies.items():
            calibrate_router(policy, features[name])
        one = slice_batch(batch, 1)

        # batch 1: the closed-loop case, end to end
        rounds = settings.paper_b1_rounds if setup.name == PAPER.name else settings.small_b1_rounds
        inner = 1 if setup.name == PAPER.name else settings.small_b1_inner
        cases = {name: (lambda p=p, one=one: p(one)) for name, p in policies.items()}
        log(f"inference {setup.name} b1: {len(cases)} ablations x {rounds} rounds x {inner} calls")
        with torch.inference_mode():
            timings = timed(settings, cases, rounds, inner, log=log, what=f"{setup.name} b1")
        rows += rows_vs_baseline("inference", setup.short, 1, timings, BASELINE, 1, "ms/frame")

        # batch 96
        if setup.name == PAPER.name and not settings.full:
            assert image_feature is not None
            rows += _paper_big_batch_composed(policies, batch, image_feature, setup, settings, log)
        else:
            cases = {name: (lambda p=p, b=batch: p(b)) for name, p in policies.items()}
            rounds = settings.b96_rounds if setup.name == EMBEDDED.name else max(1, settings.b96_rounds // 9)
            log(f"inference {setup.name} b{big}: {len(cases)} ablations x {rounds} rounds")
            notes = {name: utilisation_note(p, batch) for name, p in policies.items()}
            with torch.inference_mode():
                timings = timed(settings, cases, rounds, log=log, what=f"{setup.name} b{big}")
            rows += rows_vs_baseline(
                "inference", setup.short, big, timings, BASELINE, big, "ms/frame", notes=notes
            )
        del policies
    return rows


def _jitter_rows(feature: Tensor, rows: int, seed: int, nonnegative: bool = True) -> Tensor:
    """``rows`` feature vectors from a few real ones: repeated, with noise of their own spread."""
    if feature.shape[0] >= rows:
        return feature[:rows]
    g = torch.Generator().manual_seed(seed)
    reps = feature.repeat(math.ceil(rows / feature.shape[0]), 1)[:rows]
    spread = feature.std(0, keepdim=True) if feature.shape[0] > 1 else feature.abs().mean() * 0.1
    out = reps + torch.randn(reps.shape, generator=g) * (spread + 1e-3)
    return out.clamp_min(0) if nonnegative else out


def _paper_big_batch_composed(
    policies: dict[str, nn.Module],
    batch: Batch,
    image_feature: Tensor,
    setup: Setup,
    settings: Settings,
    log: Log,
) -> list[Row]:
    """Paper config at batch 96 as backbone + rest: the ResNet-34 forward is the same module in every ablation,
    so it is timed once (per frame, at a smaller batch) and added to each ablation's own remainder (measurement
    encoder, join, router, experts) timed at batch 96 on real backbone features."""
    big = settings.big_batch
    k = settings.paper_b96_backbone_batch
    baseline = policies[BASELINE]
    small = slice_batch(batch, k)
    log(
        f"inference paper b{big} (composed): ResNet-34 at batch {k} x {settings.paper_b96_backbone_rounds} rounds"
    )
    with torch.inference_mode():
        backbone = timed(
            settings,
            {"backbone": lambda: baseline.image_encoder(small["image"])},
            settings.paper_b96_backbone_rounds,
        )
    per_frame = backbone.median("backbone") / k
    with contextlib.ExitStack() as stack:
        for p in policies.values():
            stack.enter_context(image_feature_fixed(p, image_feature))
        notes = {name: utilisation_note(p, batch) for name, p in policies.items()}
        cases = {name: (lambda p=p: p(batch)) for name, p in policies.items()}
        log(
            f"inference paper b{big} (composed): remainder, {len(cases)} ablations x {settings.b96_rounds} rounds"
        )
        with torch.inference_mode():
            rest = timed(settings, cases, settings.b96_rounds, log=log, what=f"paper b{big} rest")
    # per round: (96 * backbone per frame + rest) / same for the baseline
    composed = Timings({name: [big * per_frame + t for t in rest.seconds[name]] for name in rest.seconds})
    note = (
        f"composed: ResNet-34 {1e3 * per_frame:.0f} ms/frame (timed at batch {k}) + remainder at batch {big}"
    )
    rows = rows_vs_baseline(
        "inference",
        setup.short,
        big,
        composed,
        BASELINE,
        big,
        "ms/frame",
        notes={n: f"{note}; {notes[n]}" for n in notes},
    )
    rows += rows_vs_baseline("inference-rest", setup.short, big, rest, BASELINE, big, "ms/frame", notes=notes)
    return rows

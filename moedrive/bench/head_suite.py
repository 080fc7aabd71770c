"""``head``: router + chosen expert (encoders excluded) vs one plain TCP GRU decoder, batch 1 and 96."""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from typing import Any

import torch

from moedrive.bench.reference import TCPDecoder
from moedrive.bench.rows import Log, Row, Settings, rows_vs_baseline, timed
from moedrive.bench.setups import (
    BASELINE,
    EMBEDDED,
    build_policies,
    calibrate_router,
    encode_fixed,
    slice_batch,
    synthetic_batch,
    utilisation_note,
)
from moedrive.types import TARGET_POINT


def head_suite(settings: Settings, log: Log) -> list[Row]:
    """(b) router + chosen expert (policy.forward with the encoders cut out) vs one nn.GRUCell TCP decoder."""
    big = settings.big_batch
    policies = build_policies(EMBEDDED, settings.ablations, seed=settings.seed)
    batch = synthetic_batch(big, EMBEDDED.image_size, seed=settings.seed, teacher=False)
    with (
        torch.inference_mode()
    ):  # each policy's own router/bank input: F (per-expert join) or the join output
        features = {name: p.encode(batch)[0] for name, p in policies.items()}
    for name, policy in policies.items():
        calibrate_router(policy, features[name])
    # the baseline is one TCP planner of GEMINUS' layout: with the paper's per-expert join it has that join too
    reference = policies.get("geminus", policies[BASELINE])
    expert_join = tuple(int(w) for w in getattr(reference.experts.config, "join", ()) or ())
    torch.manual_seed(settings.seed)
    gru = TCPDecoder(input_dim=reference.feature_dim, join=expert_join).eval()
    gru_feature = features["geminus" if "geminus" in policies else BASELINE]
    rows: list[Row] = []
    for size, rounds, inner in (
        (1, settings.head_b1_rounds, settings.head_b1_inner),
        (big, settings.head_b96_rounds, 1),
    ):
        sub = slice_batch(batch, size)
        f, target = gru_feature[:size], sub[TARGET_POINT]
        with contextlib.ExitStack() as stack:
            for name, p in policies.items():
                stack.enter_context(encode_fixed(p, features[name][:size]))
            cases: dict[str, Callable[[], Any]] = {"gru_decoder": lambda f=f, t=target: gru(f, t)}
            cases.update({name: (lambda p=p, b=sub: p(b)) for name, p in policies.items()})
            notes = {name: utilisation_note(p, sub) for name, p in policies.items()}
            log(f"head b{size}: {len(cases)} cases x {rounds} rounds x {inner} calls")
            with torch.inference_mode():
                timings = timed(settings, cases, rounds, inner, log=log, what=f"head b{size}")
        layout = (
            f"F {reference.feature_dim} + join {'-'.join(map(str, expert_join))}" if expert_join else "256"
        )
        rows += rows_vs_baseline(
            "head", f"planner feature {layout}", size, timings, "gru_decoder", 1, "ms/call", notes=notes
        )
    return rows

"""``dispatch``: the expert dispatch schemes against each other (the measurement behind ``dispatch: auto``)."""

from __future__ import annotations

import torch
from torch import nn

from moedrive.bench.rows import Log, Row, Settings, rows_vs_baseline, timed
from moedrive.bench.setups import EMBEDDED, model_configs, synthetic_batch, train_step
from moedrive.types import TARGET_POINT

DISPATCH_BASELINE = "grouped"


def dispatch_suite(settings: Settings, log: Log) -> list[Row]:
    """Expert dispatch schemes against each other (vs ``grouped``): the measurement behind ``dispatch: auto``.

    Bank alone (GEMINUS' 6-expert bank, samples routed to the scene experts by label) at batch 1 and 96 in
    inference, and at batch 96 forward + backward; then whole GEMINUS training steps (embedded config) per scheme.
    """
    import copy

    from moedrive.models.experts import DISPATCH_MODES
    from moedrive.training.module import MoEDriveModule

    modes = [m for m in DISPATCH_MODES if m != "auto"]
    size = settings.train_batch
    batch = synthetic_batch(size, EMBEDDED.image_size, seed=settings.seed, teacher=True)
    cfg = model_configs(["geminus"], EMBEDDED.encoder)["geminus"]
    torch.manual_seed(settings.seed)
    base = MoEDriveModule(model=cfg)
    with torch.no_grad():
        feature = base.policy.eval().encode(batch)[0]
    bank = base.policy.experts
    scene = batch["scenario"] + 1  # GEMINUS' scene experts by label (training routing)
    target = batch[TARGET_POINT]
    rows: list[Row] = []

    def bank_mode(mode: str) -> nn.Module:
        copy_ = copy.deepcopy(bank)
        copy_.config = copy.copy(bank.config)
        copy_.config.dispatch = mode
        return copy_

    banks = {m: bank_mode(m) for m in modes}
    for n in (1, size):
        f, t, index = feature[:n], target[:n], scene[:n]
        for b in banks.values():
            b.eval()
        cases = {m: (lambda b=b, f=f, t=t, i=index: b(f, t, i)) for m, b in banks.items()}
        rounds = settings.head_b1_rounds if n == 1 else settings.head_b96_rounds
        inner = settings.head_b1_inner if n == 1 else 1
        log(f"dispatch: bank inference b{n}, {len(cases)} schemes x {rounds} rounds")
        with torch.inference_mode():
            timings = timed(settings, cases, rounds, inner)
        rows += rows_vs_baseline(
            "dispatch-bank-eval", "geminus bank", n, timings, DISPATCH_BASELINE, 1, "ms/call"
        )

    def fwd_bwd(b: nn.Module) -> None:
        f = feature.clone().requires_grad_()
        out = b(f, target, scene)
        (out.waypoints.square().mean() + out.value.square().mean() + out.feature.square().mean()).backward()

    def fwd_bwd_constant(b: nn.Module) -> None:
        f = feature.clone().requires_grad_()
        out = b(f, target, 0)
        (out.waypoints.square().mean() + out.value.square().mean() + out.feature.square().mean()).backward()

    for b in banks.values():
        b.train()
    cases = {m: (lambda b=b: fwd_bwd(b)) for m, b in banks.items()}
    cases["constant (global, int index)"] = lambda b=banks[DISPATCH_BASELINE]: fwd_bwd_constant(b)

    log(f"dispatch: bank forward+backward b{size}, {len(cases)} cases x {settings.head_b96_rounds} rounds")
    timings = timed(settings, cases, settings.head_b96_rounds)
    rows += rows_vs_baseline(
        "dispatch-bank-train", "geminus bank", size, timings, DISPATCH_BASELINE, 1, "ms/step"
    )

    modules, optimizers = {}, {}
    for m in modes:
        mcfg = copy.deepcopy(cfg)
        mcfg["experts"]["dispatch"] = m
        torch.manual_seed(settings.seed)
        modules[m] = MoEDriveModule(model=mcfg).train()
        optimizers[m] = modules[m].configure_optimizers()["optimizer"]

    cases = {m: (lambda mod=mod, o=optimizers[m]: train_step(mod, o, batch)) for m, mod in modules.items()}
    log(f"dispatch: GEMINUS training step b{size}, {len(cases)} schemes x {settings.train_rounds} rounds")
    timings = timed(settings, cases, settings.train_rounds, warmup=settings.train_warmup)
    rows += rows_vs_baseline(
        "dispatch-train-step",
        "embedded geminus",
        size,
        timings,
        DISPATCH_BASELINE,
        size,
        "samples/s",
        throughput=True,
    )
    return rows

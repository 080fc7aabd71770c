"""``train``: training samples/s (forward, losses, backward, Adam step) of each ablation vs SingleExpert."""

from __future__ import annotations

import torch

from moedrive.bench.rows import Log, Row, Settings, rows_vs_baseline, timed
from moedrive.bench.setups import (
    BASELINE,
    EMBEDDED,
    calibrate_router,
    model_configs,
    synthetic_batch,
    train_step,
)


def train_suite(settings: Settings, log: Log) -> list[Row]:
    """(c) training step throughput (forward, GEMINUS losses, backward, Adam step), embedded config."""
    from moedrive.training.module import MoEDriveModule

    size = settings.train_batch
    batch = synthetic_batch(size, EMBEDDED.image_size, seed=settings.seed, teacher=True)
    modules, optimizers = {}, {}
    for name, cfg in model_configs(settings.ablations, EMBEDDED.encoder).items():
        torch.manual_seed(settings.seed)
        module = MoEDriveModule(model=cfg)
        with torch.no_grad():
            feature = module.policy.eval().encode(batch)[0]
        calibrate_router(module.policy, feature)
        module.train()
        modules[name] = module
        optimizers[name] = module.configure_optimizers()["optimizer"]

    cases = {name: (lambda m=m, o=optimizers[name]: train_step(m, o, batch)) for name, m in modules.items()}
    log(
        f"train b{size}: {len(cases)} ablations x {settings.train_rounds} rounds (+{settings.train_warmup} warm-up)"
    )
    timings = timed(
        settings, cases, settings.train_rounds, warmup=settings.train_warmup, log=log, what="train"
    )
    return rows_vs_baseline("train", "embedded", size, timings, BASELINE, size, "samples/s", throughput=True)

"""The four paper ablations and GEMINUS-LoRA train and test in both layouts (tiny synthetic runs, in process).

``model/join=per_expert`` (the paper layout: every expert owns its join, the router reads F) and
``model/join=shared`` (one join, small experts, the router reads the join's output) are composed from the same
parts; this runs each experiment in each layout for one small epoch, as ``moedrive fit`` / ``test`` would.
"""

from __future__ import annotations

import math

import pytest
import torch

EXPERIMENTS = ["single_expert", "vanilla_moe", "scenario_moe", "geminus", "geminus_lora"]
LAYOUTS = ["per_expert", "shared"]
DATA = [
    "data=synthetic",
    "data.dataset.num_samples={train:48,val:16,test:24}",
    "data.batch_size=16",
    "data.eval_batch_size=24",
]


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny models: one thread is fastest on a busy machine
    yield
    torch.set_num_threads(threads)


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("experiment", EXPERIMENTS)
def test_ablation_trains_and_tests_in_both_layouts(experiment, layout):
    import lightning as L
    from omegaconf import OmegaConf

    from moedrive.cli.summary import compose_config
    from moedrive.models.policy import validate_model_config
    from moedrive.training.datamodule import DrivingDataModule
    from moedrive.training.module import MoEDriveModule

    cfg = compose_config([f"experiment={experiment}", f"model/join={layout}", *DATA])
    model = OmegaConf.to_container(cfg.model, resolve=True)
    validate_model_config(model, list(cfg.data.dataset.image_size))
    L.seed_everything(0, verbose=False)
    module = MoEDriveModule(model=model, loss=cfg.loss, optimizer=cfg.optimizer)
    policy = module.policy
    f_dim = policy.image_encoder.out_dim + policy.measurement_encoder.out_dim  # F (256 + 128 with `small`)
    if layout == "per_expert":
        assert len(policy.join) == 0 and len(policy.experts.join) == 3 and policy.feature_dim == f_dim
    else:
        assert len(policy.join) > 0 and len(policy.experts.join) == 0 and policy.feature_dim == 256
    first_join = policy.experts.join[0] if layout == "per_expert" else policy.join[0][0]
    before = first_join.weight.detach().clone()

    datamodule = DrivingDataModule(**OmegaConf.to_container(cfg.data, resolve=True))
    trainer = L.Trainer(
        max_epochs=1,
        accelerator="cpu",
        devices=1,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
    )
    trainer.fit(module, datamodule=datamodule)
    trainer.test(module, datamodule=datamodule, verbose=False)
    metrics = module.last_metrics["test"]
    assert metrics["num_samples"] == 24
    assert all(math.isfinite(v) for v in metrics["l2"].values())
    assert sum(v for v in metrics["expert_utilization"].values() if v is not None) == pytest.approx(1.0)
    assert list(metrics["expert_utilization"]) == policy.expert_names
    assert (metrics["tau"] == 0.5) == experiment.startswith("geminus")
    assert not torch.equal(first_join.weight.detach(), before)  # the join trained, wherever it lives

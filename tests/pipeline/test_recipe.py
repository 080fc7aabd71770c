"""The embedded-data recipe of the demo and the study: the last epoch at a tenth of the learning rate."""

from __future__ import annotations

import pytest
import torch

from moedrive.cli.summary import compose_config as compose
from moedrive.pipeline.recipe import fit_recipe


@pytest.mark.parametrize("epochs, milestones", [(5, [4]), (2, [1]), (1, [])])
def test_the_recipe_composes_and_drops_the_rate_for_the_last_epoch_only(epochs, milestones):
    cfg = compose(["experiment=geminus", "data=embedded", *fit_recipe(epochs)])
    assert cfg.trainer.max_epochs == epochs and list(cfg.optimizer.lr_milestones) == milestones
    opt = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=cfg.optimizer.lr)
    schedule = torch.optim.lr_scheduler.MultiStepLR(
        opt, list(cfg.optimizer.lr_milestones), cfg.optimizer.lr_gamma
    )
    rates = []
    for _ in range(epochs):  # stepped per epoch, as MoEDriveModule's scheduler is
        rates.append(opt.param_groups[0]["lr"])
        opt.step()
        schedule.step()
    assert rates[:-1] == [1e-3] * (epochs - 1)
    assert rates[-1] == pytest.approx(1e-3 * (0.1 if epochs > 1 else 1.0))


def test_the_recipe_refuses_zero_epochs():
    with pytest.raises(ValueError, match="epochs must be >= 1"):
        fit_recipe(0)

from __future__ import annotations

import pytest
import torch

from moedrive.models.experts import GRUExpertBank, GRUExpertConfig, LoRAExpertBank, LoRAExpertConfig
from moedrive.models.losses import LossWeights, compute_losses
from moedrive.models.policy import DrivingPolicy
from moedrive.testing import random_batch, tiny_model


def _tcp_reference(bank: GRUExpertBank, expert: int, feature, target):
    """TCP's decoder built from torch's own GRUCell + Linear with the bank's weights for one expert."""
    cell, head = torch.nn.GRUCell(4, 256), torch.nn.Linear(256, 2)
    with torch.no_grad():
        cell.weight_ih.copy_(bank.gru_ih.weight[expert])
        cell.bias_ih.copy_(bank.gru_ih.bias[expert])
        cell.weight_hh.copy_(bank.gru_hh.weight[expert])
        cell.bias_hh.copy_(bank.gru_hh.bias[expert])
        head.weight.copy_(bank.output.weight[expert])
        head.bias.copy_(bank.output.bias[expert])
        h, x, out = feature, torch.zeros(feature.shape[0], 2), []
        for _ in range(4):
            h = cell(torch.cat([x, target], 1), h)
            x = x + head(h)
            out.append(x)
    return torch.stack(out, 1)


@pytest.mark.parametrize("dispatch", ["gather", "grouped"])
def test_gru_bank_is_tcps_gru_decoder(dispatch):
    torch.manual_seed(0)
    bank = GRUExpertBank(GRUExpertConfig(dispatch=dispatch), ["a", "b", "c"], 256).eval()
    feature, target = torch.randn(6, 256), torch.randn(6, 2)
    index = torch.tensor([0, 1, 2, 2, 1, 0])
    with torch.no_grad():
        routed = bank(feature, target, index).waypoints
        every = bank(feature, target, None).waypoints
    for e in range(3):
        reference = _tcp_reference(bank, e, feature, target)
        assert torch.allclose(every[e], reference, atol=1e-5)
        assert torch.allclose(routed[index == e], reference[index == e], atol=1e-5)


def test_lora_experts_start_as_the_shared_decoder_and_global_has_no_adapter():
    torch.manual_seed(0)
    bank = LoRAExpertBank(LoRAExpertConfig(dropout=0.0), ["global", "m", "o"], 256).eval()
    feature, target = torch.randn(4, 256), torch.randn(4, 2)
    every = bank(feature, target, None).waypoints
    assert torch.allclose(every[0], every[1]) and torch.allclose(every[0], every[2])  # B = 0 at init
    assert bank.gru_hh.lora_a.shape[0] == 2  # adapters for the two scene experts only
    with torch.no_grad():
        bank.gru_hh.lora_b.normal_()
    every = bank(feature, target, None).waypoints
    assert not torch.allclose(every[0], every[1])
    plain = GRUExpertBank(GRUExpertConfig(dropout=0.0), ["global"], 256).eval()
    with torch.no_grad():
        for name in ("gru_ih", "gru_hh", "output"):
            getattr(plain, name).weight.copy_(getattr(bank, name).weight[None])
            getattr(plain, name).bias.copy_(getattr(bank, name).bias[None])
        assert torch.allclose(plain(feature, target, None).waypoints[0], every[0], atol=1e-5)


def test_geminus_loss_is_the_papers_weighted_sum_and_trains_only_routed_scene_experts():
    torch.manual_seed(0)
    policy = DrivingPolicy(**tiny_model({"name": "dual_aware"}))
    batch = random_batch(batch_size=6)
    batch["scenario"] = torch.tensor([0, 0, 1, 1, 0, 1])  # scene experts 1 and 2 only
    weights = LossWeights()
    policy.train()
    out = policy(batch)
    losses = compute_losses(out, batch, policy.router, weights)
    expected = (
        weights.global_expert * losses["global"]
        + weights.adaptive * losses["adaptive"]
        + weights.scenario * losses["scenario"]
        + weights.speed * losses["speed"]
    )
    assert losses["loss"].item() == pytest.approx(expected.item(), rel=1e-6)
    adaptive = losses["adaptive/traj"] + 0.05 * losses["adaptive/feature"] + 0.001 * losses["adaptive/value"]
    assert losses["adaptive"].item() == pytest.approx(adaptive.item(), rel=1e-6)
    losses["loss"].backward()
    grad = policy.experts.gru_hh.weight.grad
    per_expert = grad.abs().flatten(1).sum(1)
    assert per_expert[0] > 0  # global: every sample
    assert per_expert[1] > 0 and per_expert[2] > 0  # routed scene experts
    assert torch.all(per_expert[3:] == 0)  # experts with no routed sample get no gradient


def test_distillation_terms_only_with_teacher_targets():
    policy = DrivingPolicy(**tiny_model({"name": "single"})).train()
    with_teacher = compute_losses(policy(random_batch()), random_batch(), policy.router, LossWeights())
    no_teacher_batch = random_batch(teacher=False)
    without = compute_losses(policy(no_teacher_batch), no_teacher_batch, policy.router, LossWeights())
    assert "adaptive/feature" in with_teacher and "adaptive/value" in with_teacher
    assert "adaptive/feature" not in without and "global" not in without


def test_unknown_loss_weight_is_rejected():
    with pytest.raises(ValueError, match="lambda_traj"):
        LossWeights.from_dict({"lambda_traj": 1.0})

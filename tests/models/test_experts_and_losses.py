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
        + policy.router.config.scenario_weight * losses["scenario"]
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


def test_router_owned_weights_moved_out_of_the_loss_config():
    # a checkpoint written before the move carries the paper defaults: accepted (the router has the same)
    assert LossWeights.from_dict({"scenario": 1.0, "balance": 0.01, "traj": 1.0}) == LossWeights()
    with pytest.raises(ValueError, match=r"loss.balance=0.1: .*model.router.balance_weight=0.1"):
        LossWeights.from_dict({"balance": 0.1})
    with pytest.raises(ValueError, match=r"model.router.scenario_weight=2.0"):
        LossWeights.from_dict({"scenario": 2.0})


def test_router_config_weights_its_auxiliary_terms():
    torch.manual_seed(0)
    batch = random_batch(batch_size=6)
    totals = {}
    for weight in (1.0, 3.0):
        torch.manual_seed(0)
        policy = DrivingPolicy(**tiny_model({"name": "dual_aware", "scenario_weight": weight})).train()
        torch.manual_seed(1)
        losses = compute_losses(policy(batch), batch, policy.router, LossWeights())
        totals[weight] = (losses["loss"].item(), losses["scenario"].item())
    (one, ce), (three, ce3) = totals[1.0], totals[3.0]
    assert ce == pytest.approx(ce3) and three - one == pytest.approx(2.0 * ce, rel=1e-5)


def test_a_plugin_routers_own_term_is_weighted_by_its_own_config_field():
    """No ``+loss.my_term=...``: the router's dataclass carries ``<term>_weight``."""
    from dataclasses import dataclass

    from moedrive.models.routers import Router
    from moedrive.registry import ROUTERS, register_router
    from moedrive.types import RoutingDecision

    @dataclass
    class SpreadConfig:
        num_experts: int = 3
        spread_weight: float = 0.25

    @register_router("test_spread_router", config=SpreadConfig)
    class SpreadRouter(Router):
        def __init__(self, config: SpreadConfig, input_dim: int) -> None:
            super().__init__()
            self.config = config
            self.expert_names = [f"e{i}" for i in range(config.num_experts)]
            self.gate = torch.nn.Linear(input_dim, config.num_experts)

        def forward(self, feature, scenario=None):
            probs = self.gate(feature).softmax(-1)
            return RoutingDecision(assignment=probs.argmax(-1), probs=probs)

        def losses(self, decision, scenario):
            return {"spread": decision.probs.max(-1).values.mean()}

    try:
        batch = random_batch(batch_size=4)
        torch.manual_seed(0)
        policy = DrivingPolicy(**tiny_model({"name": "test_spread_router"})).train()
        torch.manual_seed(1)
        losses = compute_losses(policy(batch), batch, policy.router, LossWeights())
        torch.manual_seed(1)
        policy.router.config.spread_weight = 0.0
        without = compute_losses(policy(batch), batch, policy.router, LossWeights())
        assert losses["loss"].item() - without["loss"].item() == pytest.approx(
            0.25 * losses["spread"].item(), rel=1e-5
        )
    finally:
        ROUTERS.unregister("test_spread_router")


def _tcp_planner_reference(bank: GRUExpertBank, expert: int, feature, target):
    """TCP's planner (join MLP with ReLUs, then the GRU decoder) from torch modules with one expert's weights."""
    join = [torch.nn.Linear(*layer.weight.shape[:0:-1]) for layer in bank.join]
    with torch.no_grad():
        for module, layer in zip(join, bank.join):
            module.weight.copy_(layer.weight[expert])
            module.bias.copy_(layer.bias[expert])
        j = feature
        for module in join:
            j = torch.relu(module(j))
    return _tcp_reference(bank, expert, j, target)


@pytest.mark.parametrize("dispatch", ["gather", "grouped", "segment"])
def test_per_expert_layout_is_tcps_whole_planner_per_expert(dispatch):
    torch.manual_seed(0)
    cfg = GRUExpertConfig(join=[96, 256], dispatch=dispatch)
    bank = GRUExpertBank(cfg, ["a", "b", "c"], 40).eval()
    assert bank.join[0].weight.shape == (3, 96, 40) and bank.join[1].weight.shape == (3, 256, 96)
    feature, target = torch.randn(6, 40), torch.randn(6, 2)
    index = torch.tensor([0, 1, 2, 2, 1, 0])
    with torch.no_grad():
        routed = bank(feature, target, index).waypoints
        every = bank(feature, target, None).waypoints
        single = bank(feature, target, 1).waypoints
    for e in range(3):
        reference = _tcp_planner_reference(bank, e, feature, target)
        torch.testing.assert_close(every[e], reference, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(routed[index == e], reference[index == e], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(single, _tcp_planner_reference(bank, 1, feature, target), atol=1e-5, rtol=1e-5)


def test_planner_widths_must_agree_naming_the_keys():
    with pytest.raises(
        ValueError, match=r"model.experts.hidden=256: must equal the planner feature size 128"
    ):
        GRUExpertBank(GRUExpertConfig(join=[128]), ["a"], 40)
    with pytest.raises(ValueError, match=r"model.experts.hidden=256: .* 40 \(the policy feature"):
        GRUExpertBank(GRUExpertConfig(), ["a"], 40)
    with pytest.raises(ValueError, match=r"model.experts.num_waypoints=0: must be a positive integer"):
        GRUExpertConfig(num_waypoints=0)
    with pytest.raises(ValueError, match=r"model.experts.dispatch='padded'"):
        GRUExpertConfig(dispatch="padded")


def test_lora_in_the_per_expert_layout_adapts_the_join_too():
    torch.manual_seed(0)
    bank = LoRAExpertBank(LoRAExpertConfig(join=[64, 256], dropout=0.0), ["global", "m", "o"], 40).eval()
    feature, target = torch.randn(4, 40), torch.randn(4, 2)
    with torch.no_grad():
        every = bank(feature, target, None).waypoints
        assert torch.allclose(every[0], every[1]) and torch.allclose(every[0], every[2])  # B = 0 at init
        bank.join[0].lora_b.normal_()  # only the first join layer's adapters
        every = bank(feature, target, None).waypoints
    assert torch.allclose(every[0], bank(feature, target, 0).waypoints, atol=1e-6)
    assert not torch.allclose(every[0], every[1])
    counts, shared = bank.parameter_counts()
    assert shared == 0 and counts["global"] == sum(
        m.weight.numel() + m.bias.numel() for m in bank.modules() if hasattr(m, "lora_a")
    )
    assert sum(counts.values()) == sum(p.numel() for p in bank.parameters())

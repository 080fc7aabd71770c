from __future__ import annotations

import math

import pytest
import torch

from moedrive.models.routers import DualAwareRouter, normalized_entropy
from moedrive.registry import ROUTERS


def test_normalized_entropy_bounds_and_value():
    uniform = torch.full((1, 5), 0.2)
    certain = torch.tensor([[1.0, 0, 0, 0, 0]])
    p = torch.tensor([[0.5, 0.5, 0.0, 0.0, 0.0]])
    assert normalized_entropy(uniform).item() == pytest.approx(1.0)
    assert normalized_entropy(certain).item() == pytest.approx(0.0, abs=1e-9)
    assert normalized_entropy(p).item() == pytest.approx(math.log(2) / math.log(5))


def _dual(tau: float) -> DualAwareRouter:
    router = ROUTERS.build({"name": "dual_aware", "tau": tau, "hidden": []}, input_dim=5)
    with torch.no_grad():  # logits = feature: the router's scores are whatever we feed in
        router.classifier[0].weight.copy_(torch.eye(5))
        router.classifier[0].bias.zero_()
    return router.eval()


def test_dual_aware_falls_back_to_global_at_and_above_tau():
    confident = torch.tensor([[8.0, 0, 0, 0, 0]])  # low uncertainty, scene 0 -> expert 1 ("merging")
    flat = torch.zeros(1, 5)  # U = 1
    router = _dual(0.5)
    assert router.expert_names[0] == "global" and router.expert_names[1] == "merging"
    assert router(confident).assignment.tolist() == [1]
    assert router(flat).assignment.tolist() == [0]
    # tau = 0: U >= 0 always -> global; tau = 1.01: never global
    assert _dual(0.0)(torch.cat([confident, flat])).assignment.tolist() == [0, 0]
    assert _dual(1.01)(torch.cat([confident, flat])).assignment.tolist() == [1, 1]
    # exactly at the threshold: U >= tau takes the Global Expert
    u = float(normalized_entropy(torch.softmax(confident, -1)))
    assert _dual(u)(confident).assignment.tolist() == [0]


def test_label_routing_in_training_and_scenario_loss():
    router = _dual(0.5).train()
    feature = torch.zeros(3, 5)
    labels = torch.tensor([4, 0, 2])
    decision = router(feature, labels)
    assert decision.assignment.tolist() == [5, 1, 3]  # label i -> expert i + 1 (after global)
    loss = router.losses(decision, labels)["scenario"]
    assert loss.item() == pytest.approx(math.log(5), rel=1e-6)  # uniform logits
    router_by_argmax = ROUTERS.build(
        {"name": "scenario_aware", "train_routing": "router"}, input_dim=5
    ).train()
    assert router_by_argmax(feature, labels).assignment.shape == (3,)
    with pytest.raises(ValueError, match="needs 'scenario'"):
        _dual(0.5).train()(feature)


def test_a_detached_classifier_input_keeps_the_scenario_loss_out_of_the_shared_feature():
    labels = torch.tensor([4, 0, 2])
    for name in ("dual_aware", "scenario_aware"):
        grads = {}
        for detach in (False, True):
            torch.manual_seed(0)
            router = ROUTERS.build({"name": name, "detach_input": detach}, input_dim=5).train()
            feature = torch.randn(3, 5, requires_grad=True)
            decision = router(feature, labels)
            router.losses(decision, labels)["scenario"].backward()
            grads[detach] = (feature.grad, router.classifier[0].weight.grad)
        # the classifier learns the same either way; only the attached feature gets the scenario gradient
        assert grads[False][0] is not None and grads[False][0].abs().sum() > 0
        assert grads[True][0] is None
        assert torch.allclose(grads[True][1], grads[False][1])


def test_topk_gate_scaling_and_switch_balance_loss():
    # the plain Switch gate (the raw feature): logits = feature
    router = ROUTERS.build(
        {"name": "topk", "num_experts": 2, "hidden": [], "input_norm": "none"}, input_dim=2
    )
    with torch.no_grad():
        router.gate[0].weight.copy_(torch.eye(2))
        router.gate[0].bias.zero_()
    feature = torch.tensor([[2.0, 0.0], [2.0, 0.0], [0.0, 1.0]])
    decision = router(feature)
    probs = torch.softmax(feature, -1)
    assert decision.assignment.tolist() == [0, 0, 1]
    assert torch.allclose(decision.gate, probs.max(-1).values)
    f = torch.tensor([2 / 3, 1 / 3])
    expected = 2 * (f * probs.mean(0)).sum()
    assert router.losses(decision, None)["balance"].item() == pytest.approx(expected.item(), rel=1e-6)


def test_a_standardised_gate_input_spreads_nearly_parallel_features_over_the_experts():
    """Frames whose features share one large common part (as driving frames' do) all reach one expert through
    a plain linear gate; standardised per feature (``input_norm: batch``) they spread over the experts."""
    torch.manual_seed(0)
    common = 3.0 * torch.rand(64)  # non-negative, like the join's ReLU output
    feature = common + 0.2 * torch.randn(256, 64)  # mean pairwise cosine about 0.99
    cos = torch.nn.functional.cosine_similarity(feature[:, None], feature[None], dim=-1).mean()
    assert cos > 0.95
    max_shares = {}
    for norm in ("none", "batch"):
        shares = []
        for seed in range(5):
            torch.manual_seed(seed)
            router = ROUTERS.build({"name": "topk", "num_experts": 5, "input_norm": norm}, input_dim=64)
            assignment = router.train()(feature).assignment
            shares.append(torch.bincount(assignment, minlength=5).max().item() / len(assignment))
        max_shares[norm] = shares
    assert min(max_shares["none"]) > 0.8, max_shares  # one expert takes (nearly) every frame
    assert max(max_shares["batch"]) < 0.5, max_shares
    with pytest.raises(ValueError, match=r"model.router.input_norm='layer'"):
        ROUTERS.build({"name": "topk", "input_norm": "layer"}, input_dim=8)


def test_topk_with_k2_runs_two_slots_with_renormalised_gates():
    router = ROUTERS.build({"name": "topk", "num_experts": 4, "k": 2}, input_dim=8)
    decision = router(torch.randn(5, 8))
    slots = decision.slots()
    assert len(slots) == 2
    assert torch.allclose(slots[0][1] + slots[1][1], torch.ones(5))
    with pytest.raises(ValueError, match="k=5"):
        ROUTERS.build({"name": "topk", "num_experts": 4, "k": 5}, input_dim=8)


def test_tau_must_be_non_negative_at_build_and_at_test_time():
    with pytest.raises(ValueError, match=r"model.router.tau=-1.0: must be >= 0"):
        ROUTERS.build({"name": "dual_aware", "tau": -1.0}, input_dim=5)
    router = _dual(1.5)  # > 1: never the Global Expert (documented), accepted
    assert router.tau == 1.5
    with pytest.raises(ValueError, match=r"model.router.tau=-0.1"):
        router.tau = -0.1
    assert router.tau == 1.5
    with pytest.raises(ValueError, match=r"model.router.k=5"):
        ROUTERS.build({"name": "topk", "num_experts": 4, "k": 5}, input_dim=8)
    with pytest.raises(ValueError, match=r"model.router.scenario_weight=-1"):
        ROUTERS.build({"name": "scenario_aware", "scenario_weight": -1.0}, input_dim=8)


def test_threshold_router_protocol_names_what_the_tau_sweep_and_metrics_use():
    from moedrive.models.routers import ThresholdRouter, router_tau

    dual = _dual(0.3)
    assert isinstance(dual, ThresholdRouter) and router_tau(dual) == 0.3
    for name in ("scenario_aware", "topk", "single"):
        other = ROUTERS.build({"name": name}, input_dim=8)
        assert not isinstance(other, ThresholdRouter) and router_tau(other) is None
    probs = torch.softmax(torch.tensor([[8.0, 0, 0, 0, 0], [0.0, 0, 0, 0, 0]]), -1)
    assert dual.assign_for_tau(probs, 0.3).tolist() == [1, 0]

    class Duck(torch.nn.Module):  # structural: no subclassing needed
        tau = 0.7

        def assign_for_tau(self, probs, tau, uncertainty=None):
            return probs.argmax(-1)

    assert isinstance(Duck(), ThresholdRouter) and router_tau(Duck()) == 0.7


def test_routers_own_the_weights_of_their_auxiliary_losses():
    from moedrive.models.routers import aux_loss_weight

    assert aux_loss_weight(ROUTERS.build({"name": "topk"}, input_dim=8), "balance") == 0.01  # paper values
    assert aux_loss_weight(ROUTERS.build({"name": "dual_aware"}, input_dim=8), "scenario") == 1.0
    assert aux_loss_weight(ROUTERS.build({"name": "scenario_aware"}, input_dim=8), "scenario") == 1.0
    heavy = ROUTERS.build({"name": "topk", "balance_weight": 0.5}, input_dim=8)
    assert heavy.loss_weight("balance") == 0.5
    assert aux_loss_weight(heavy, "a_term_without_a_weight_field") == 1.0


def test_the_standardised_gate_takes_a_training_batch_of_one():
    router = ROUTERS.build({"name": "topk", "num_experts": 3}, input_dim=4).train()
    assert router.config.input_norm == "batch"  # the default
    router(torch.randn(8, 4))  # running statistics move off (0, 1)
    one = torch.randn(1, 4)
    decision = router(one)  # a BatchNorm in training refuses a batch of one; this uses the running statistics
    expected = (one - router.input_norm.running_mean) / torch.sqrt(router.input_norm.running_var + 1e-5)
    assert torch.allclose(decision.logits, router.gate(expected), atol=1e-6)

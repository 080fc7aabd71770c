"""``label_rule: duplicate`` in training: a frame of a clip in two subsets trains both scene experts and the
router's cross-entropy sees both of its targets (public API: MoEDriveModule, compute_losses)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader

from moedrive.data.bench2drive import build_bench2drive_dataset
from moedrive.models.losses import compute_losses
from moedrive.testing import tiny_model
from moedrive.training.module import MoEDriveModule

CLIP = "EnterActorFlow_Town01_Route1_Weather1"  # Merging + TrafficSign


def _per_expert_grad(module: MoEDriveModule, loss: torch.Tensor) -> dict[str, float]:
    """Gradient norm of ``loss`` in each expert's own parameters (stacked banks: leading dim = experts)."""
    names = module.policy.expert_names
    module.zero_grad()
    loss.backward(retain_graph=True)
    norms = dict.fromkeys(names, 0.0)
    for pname, param in module.policy.named_parameters():
        if param.grad is None or "expert" not in pname:
            continue
        parts = pname.split(".")
        owner = next((p for p in parts if p in names), None)
        if owner is not None:  # one module per expert, named by expert
            norms[owner] += float(param.grad.norm()) ** 2
        elif param.shape[0] == len(names):  # a bank: one slice per expert
            for k, name in enumerate(names):
                norms[name] += float(param.grad[k].norm()) ** 2
    return {k: v**0.5 for k, v in norms.items()}


@pytest.mark.parametrize("rule", ["duplicate", "last"])
def test_a_doubly_labelled_frame_reaches_both_experts(make_clip, rule):
    make_clip(CLIP, n_frames=30)
    dataset = build_bench2drive_dataset(
        {"root": str(make_clip.root), "image_size": [32, 64], "index_workers": 0, "label_rule": rule}, "train"
    )
    batch = next(iter(DataLoader(dataset, batch_size=2, shuffle=False)))  # frame 0 (twice with duplicate)
    torch.manual_seed(0)
    module = MoEDriveModule(model=tiny_model({"name": "dual_aware", "tau": 0.5}))
    module.train()
    output = module.policy(batch)
    losses = compute_losses(output, batch, module.policy.router, module.loss_weights)
    grads = _per_expert_grad(module, losses["adaptive"])
    if rule == "duplicate":
        assert batch["scenario"].tolist() == [0, 4] and torch.equal(batch["image"][0], batch["image"][1])
        assert grads["merging"] > 0 and grads["traffic_sign"] > 0
        logits = output.routing.logits
        expected = F.cross_entropy(logits, torch.tensor([0, 4]))  # both targets of the one frame
        assert torch.allclose(losses["scenario"], expected)
    else:
        assert batch["scenario"].tolist() == [4, 4]
        assert grads["merging"] == 0 and grads["traffic_sign"] > 0
    for other in ("overtaking", "emergency_brake", "give_way"):
        assert grads[other] == 0, other

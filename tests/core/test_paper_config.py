"""SingleExpert with the paper configuration is exactly TCP's trajectory branch (spec section 3)."""

from __future__ import annotations

import torch

from moedrive.models.policy import DrivingPolicy


def linear(i: int, o: int) -> int:
    return i * o + o


def test_single_expert_parameter_count_matches_tcp_layer_sizes():
    import timm

    resnet34 = sum(p.numel() for p in timm.create_model("resnet34", num_classes=1000).parameters())
    measurement = linear(9, 128) + linear(128, 128)
    join = linear(1000 + 128, 512) + linear(512, 512) + linear(512, 256)
    speed = linear(1000, 256) + linear(256, 256) + linear(256, 1)
    value = linear(256, 256) + linear(256, 256) + linear(256, 1)
    feature = linear(256, 1536)
    gru_cell = 3 * 256 * (4 + 256) + 2 * 3 * 256  # GRUCell(4, 256)
    waypoint_head = linear(256, 2)
    expected = resnet34 + measurement + join + speed + value + feature + gru_cell + waypoint_head
    assert resnet34 == 21_797_672

    policy = DrivingPolicy(
        image_encoder={"name": "timm", "backbone": "resnet34", "num_features": 1000},
        measurement_encoder={"name": "tcp_measurement"},
        router={"name": "single"},
        experts={"name": "gru"},
    )
    assert sum(p.numel() for p in policy.parameters()) == expected == 23_838_124
    assert sum(p.numel() for p in policy.router.parameters()) == 0
    bank = policy.experts
    assert bank.gru_ih.weight.shape == (1, 768, 4) and bank.gru_hh.weight.shape == (1, 768, 256)
    assert bank.output.weight.shape == (1, 2, 256) and bank.feature_out.weight.shape == (1, 1536, 256)
    # 256x900 input, 4 cumulative waypoints out
    out = policy.eval()(
        {
            "image": torch.zeros(1, 3, 256, 900, dtype=torch.uint8),
            "speed": torch.zeros(1),
            "target_point": torch.zeros(1, 2),
            "command": torch.eye(6)[[3]],
        }
    )
    assert out.waypoints.shape == (1, 4, 2)

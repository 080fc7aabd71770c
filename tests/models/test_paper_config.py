"""The paper configuration's parameter counts: SingleExpert is exactly TCP's trajectory branch in both layouts, and
in the paper layout every GEMINUS expert is a whole TCP planner (join + GRU + heads) of 1,700,355 parameters."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from moedrive.models.policy import DrivingPolicy

CONF = Path(__file__).resolve().parents[2] / "conf"


def linear(i: int, o: int) -> int:
    return i * o + o


RESNET34 = 21_797_672
MEASUREMENT = linear(9, 128) + linear(128, 128)
JOIN = linear(1000 + 128, 512) + linear(512, 512) + linear(512, 256)
SPEED = linear(1000, 256) + linear(256, 256) + linear(256, 1)
VALUE = linear(256, 256) + linear(256, 256) + linear(256, 1)
FEATURE = linear(256, 1536)
GRU_CELL = 3 * 256 * (4 + 256) + 2 * 3 * 256  # GRUCell(4, 256)
WAYPOINT_HEAD = linear(256, 2)
DECODER = VALUE + FEATURE + GRU_CELL + WAYPOINT_HEAD  # an expert of the shared-join layout
PLANNER = JOIN + DECODER  # an expert of the paper layout: TCP's whole trajectory planner


def test_the_issues_numbers_are_tcps_layers():
    assert (JOIN, VALUE, FEATURE, GRU_CELL, WAYPOINT_HEAD) == (972_032, 131_841, 394_752, 201_216, 514)
    assert PLANNER == 1_700_355 and DECODER == 728_323


@pytest.mark.parametrize("layout", ["per_expert", "shared"])
def test_single_expert_parameter_count_matches_tcp_layer_sizes(layout):
    import timm

    assert sum(p.numel() for p in timm.create_model("resnet34", num_classes=1000).parameters()) == RESNET34
    expected = RESNET34 + MEASUREMENT + SPEED + PLANNER
    experts = {"name": "gru", "join": [512, 512, 256]} if layout == "per_expert" else {"name": "gru"}
    policy = DrivingPolicy(
        image_encoder={"name": "timm", "backbone": "resnet34", "num_features": 1000},
        measurement_encoder={"name": "tcp_measurement"},
        router={"name": "single"},
        experts=experts,
        join=[] if layout == "per_expert" else [512, 512, 256],
    )
    assert sum(p.numel() for p in policy.parameters()) == expected == 23_838_124
    assert sum(p.numel() for p in policy.router.parameters()) == 0
    bank = policy.experts
    assert bank.gru_ih.weight.shape == (1, 768, 4) and bank.gru_hh.weight.shape == (1, 768, 256)
    assert bank.output.weight.shape == (1, 2, 256) and bank.feature_out.weight.shape == (1, 1536, 256)
    assert policy.feature_dim == (1128 if layout == "per_expert" else 256)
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


SCENE = ["global", "merging", "overtaking", "emergency_brake", "give_way", "traffic_sign"]


def test_summary_of_the_composed_paper_configs(tmp_path):
    """`moedrive summary` composes as `fit` does: the paper layout is every paper experiment's default."""
    from moedrive.cli.summary import main, summarize

    path = tmp_path / "geminus.json"
    assert main(["experiment=geminus", "model/image_encoder=resnet34", "--json", str(path)]) == 0
    geminus = json.loads(path.read_text())
    assert geminus["experts"] == {name: PLANNER for name in SCENE}
    assert geminus["router_input_dim"] == 1128
    router = linear(1128, 256) + linear(256, 5)
    assert geminus["parts"] == {
        "image_encoder": RESNET34,
        "measurement_encoder": MEASUREMENT,
        "router": router,
        "experts": 6 * PLANNER,
        "speed_head": SPEED,
    }
    assert geminus["total"] == RESNET34 + MEASUREMENT + router + 6 * PLANNER + SPEED == 32_630_208

    single = summarize(["experiment=single_expert", "model/image_encoder=resnet34"])
    assert single["total"] == 23_838_124 and single["experts"] == {"global": PLANNER}

    shared = summarize(["experiment=geminus", "model/image_encoder=resnet34", "model/join=shared"])
    shared_router = linear(256, 256) + linear(256, 5)
    assert shared["router_input_dim"] == 256 and shared["parts"]["join"] == JOIN
    assert shared["experts"] == {name: DECODER for name in SCENE}
    assert (
        shared["total"] == RESNET34 + MEASUREMENT + JOIN + shared_router + 6 * DECODER + SPEED == 27_546_816
    )

    # GEMINUS-LoRA defaults to the shared join: the Global Expert is the shared decoder, scene experts adapters
    lora = summarize(["experiment=geminus_lora", "model/image_encoder=resnet34"])
    rank = 8
    layers = [(4, 768), (256, 768), (256, 2), (256, 256), (256, 256), (256, 1), (256, 1536)]
    adapter = sum(rank * (i + o) for i, o in layers)
    assert lora["router_input_dim"] == 256 and lora["parts"]["join"] == JOIN
    assert (
        lora["experts"] == {"global": DECODER, **{name: adapter for name in SCENE[1:]}} and adapter == 41_016
    )
    assert lora["total"] == 24_110_281


def test_summary_is_a_moedrive_command(tmp_path):
    from moedrive.testing import run_moedrive

    path = tmp_path / "counts.json"
    result = run_moedrive("summary", "experiment=scenario_moe", "model/join=shared", "--json", str(path))
    counts = json.loads(path.read_text())
    assert set(counts) == {"total", "parts", "experts", "router_input_dim"}
    assert counts["router_input_dim"] == 256 and len(counts["experts"]) == 5  # data=synthetic: small backbone
    assert sum(counts["parts"].values()) == counts["total"]
    assert "router input width: 256" in result.stdout and "merging" in result.stdout


def test_the_documented_ablations_are_geminus_with_one_key_changed():
    from omegaconf import OmegaConf

    from moedrive.cli.summary import compose_config

    def model(experiment: str) -> dict:
        return OmegaConf.to_container(compose_config([f"experiment={experiment}"]).model, resolve=True)

    geminus = model("geminus")
    assert geminus["router"]["scenario_weight"] == 1.0 and geminus["router"]["detach_input"] is False
    for experiment, key, value in (
        ("geminus_stop_gradient", "detach_input", True),
        ("geminus_no_scenario_loss", "scenario_weight", 0.0),
    ):
        ablation = model(experiment)
        assert ablation["router"].pop(key) == value
        assert ablation["router"] == {k: v for k, v in geminus["router"].items() if k != key}
        assert {k: v for k, v in ablation.items() if k != "router"} == {
            k: v for k, v in geminus.items() if k != "router"
        }
    # VanillaMoE's gate reads the standardised feature (the topk default; docs/study.md, "Why VanillaMoE's gate
    # collapses"), and the experiment sets no router key, so another router can replace topk under it
    assert model("vanilla_moe")["router"]["input_norm"] == "batch"
    assert OmegaConf.load(CONF / "experiment" / "vanilla_moe.yaml").get("model") is None

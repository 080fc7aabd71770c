"""``model.init_from``: a mixture of experts starting from one SingleExpert (TCP) checkpoint."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest
import torch

from moedrive.models.policy import DrivingPolicy, validate_model_config
from moedrive.models.tcp_init import InitFromError
from moedrive.testing import tiny_model

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "tcp"


def load_zoo():
    name = "zoo_tcp_model_fixture"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, FIXTURES / "zoo_tcp_model.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


def _save_single_expert(path: Path, model: dict, seed: int = 0) -> dict[str, torch.Tensor]:
    from moedrive.training.module import MoEDriveModule

    torch.manual_seed(seed)
    module = MoEDriveModule(model=model)
    torch.save(
        {
            "hyper_parameters": dict(module.hparams),
            "state_dict": module.state_dict(),
            "datamodule_hyper_parameters": {"dataset": {"image_size": [32, 64]}},
        },
        path,
    )
    return {k[len("policy.") :]: v for k, v in module.state_dict().items()}


def _assert_every_expert_is(policy: DrivingPolicy, single: dict[str, torch.Tensor], router_from=None) -> None:
    state = policy.state_dict()
    num = len(policy.expert_names)
    for name, value in state.items():
        if name.startswith("experts."):
            assert value.shape[0] == num
            for e in range(num):
                assert torch.equal(value[e], single[name][0]), (name, e)
        elif name.startswith("router."):
            if router_from is not None:
                assert torch.equal(value, router_from[name]), name  # as built: not from the checkpoint
        else:
            assert torch.equal(value, single[name]), name


@pytest.fixture(scope="module")
def converted_tcp(tmp_path_factory):
    from moedrive.convert import convert_tcp_checkpoint

    zoo = load_zoo()
    folder = tmp_path_factory.mktemp("tcp_init")
    torch.save(zoo.lightning_checkpoint(zoo.build_zoo_tcp(0).state_dict()), folder / "zoo.ckpt")
    convert_tcp_checkpoint(folder / "zoo.ckpt", folder / "tcp.ckpt")
    return folder / "tcp.ckpt"


def test_a_geminus_fit_starts_with_every_expert_equal_to_tcp(converted_tcp) -> None:
    """The converted Zoo TCP checkpoint -> a GEMINUS module (what ``moedrive fit experiment=geminus
    model.init_from=...`` builds): the image and measurement encoders and the speed head equal TCP's, each of
    the six experts' 20 tensors equals TCP's trajectory branch, the router is as built; and every expert plans
    TCP's waypoints."""
    from moedrive.inference import load_checkpoint, load_policy
    from moedrive.training.module import MoEDriveModule

    checkpoint = load_checkpoint(converted_tcp)
    single = {k[len("policy.") :]: v for k, v in checkpoint["state_dict"].items()}
    model = dict(checkpoint["hyper_parameters"]["model"])
    model["router"] = {"name": "dual_aware", "tau": 0.5}
    model["image_encoder"] = {**model["image_encoder"], "pretrained": True}  # no download: init_from has them
    torch.manual_seed(3)
    fresh = DrivingPolicy(
        **{**model, "init_from": None, "image_encoder": {**model["image_encoder"], "pretrained": False}}
    )
    torch.manual_seed(3)
    module = MoEDriveModule(model={**model, "init_from": str(converted_tcp)})
    policy = module.policy
    assert len(policy.expert_names) == 6 and "global" in policy.expert_names
    experts = [k for k in single if k.startswith("experts.")]
    assert len(experts) == 20  # join 3x2, GRU 4, output 2, value 3x2, feature 2
    _assert_every_expert_is(policy, single, router_from=fresh.state_dict())
    assert policy.init_report.fresh == [k for k in policy.state_dict() if k.startswith("router.")]
    assert policy.init_report.fresh  # the dual-aware router has weights, and they were not touched

    tcp, _ = load_policy(converted_tcp)
    zoo = load_zoo()
    batch = zoo.seeded_inputs(2, 64, 224, 5)
    with torch.no_grad():
        every = policy.eval()(dict(batch), all_experts=True).all_experts.waypoints  # [E, B, K, 2]
        reference = tcp(dict(batch)).waypoints
    for e in range(6):
        assert torch.allclose(every[e], reference, atol=1e-5, rtol=0), e


def test_shared_join_lora_and_vanilla_layouts(tmp_path) -> None:
    """The expert's join goes to the policy's shared join (``model/join=shared``); a LoRA bank's shared
    planner is the expert, its adapters stay as built (B = 0); a top-k router stays fresh."""
    single = _save_single_expert(
        tmp_path / "single.ckpt", tiny_model({"name": "single"}, join=[]) | _join_layout()
    )
    vanilla = DrivingPolicy(
        **(tiny_model({"name": "topk"}, join=[]) | _join_layout()), init_from=str(tmp_path / "single.ckpt")
    )
    _assert_every_expert_is(vanilla, single)

    shared = DrivingPolicy(
        **tiny_model({"name": "scenario_aware"}, join=[512, 512, 256]),
        init_from=str(tmp_path / "single.ckpt"),
    )
    for mine, theirs in ((0, 0), (2, 1), (4, 2)):
        for param in ("weight", "bias"):
            got = shared.state_dict()[f"join.0.{mine}.{param}"]
            assert torch.equal(got, single[f"experts.join.{theirs}.{param}"][0])
    for name, value in shared.state_dict().items():
        if name.startswith("experts."):
            assert all(torch.equal(value[e], single[name][0]) for e in range(value.shape[0])), name

    lora = DrivingPolicy(
        **tiny_model({"name": "dual_aware"}, experts={"name": "lora", "rank": 4}, join=[512, 512, 256]),
        init_from=str(tmp_path / "single.ckpt"),
    )
    state = lora.state_dict()
    assert torch.equal(state["experts.gru_ih.weight"], single["experts.gru_ih.weight"][0])
    assert all(not v.any() for k, v in state.items() if k.endswith("lora_b"))
    assert any(k.endswith("lora_a") for k in lora.init_report.fresh)


def _join_layout() -> dict:
    return {"experts": {"name": "gru", "join": [512, 512, 256]}}


def test_init_from_refusals(tmp_path) -> None:
    path = tmp_path / "single.ckpt"
    _save_single_expert(path, tiny_model({"name": "single"}, join=[]) | _join_layout())
    with pytest.raises(InitFromError, match=r"no such file"):
        validate_model_config({**tiny_model({"name": "single"}), "init_from": str(tmp_path / "absent.ckpt")})
    # a model without any join: the expert's join tensors have no place
    narrow = tmp_path / "narrow.ckpt"
    narrow_experts = {"name": "gru", "join": [512, 512, 192], "hidden": 192}
    _save_single_expert(narrow, tiny_model({"name": "single"}, experts=narrow_experts, join=[]))
    with pytest.raises(InitFromError, match=r"SingleExpert tensor 'experts\.join\.0\.bias' has no place"):
        DrivingPolicy(
            **tiny_model({"name": "dual_aware"}, join=[], experts={"name": "gru", "hidden": 192}),
            init_from=str(narrow),
        )
    # an expert's join where the checkpoint has a shared one: the model tensor has no counterpart
    shared = tmp_path / "shared.ckpt"
    _save_single_expert(shared, tiny_model({"name": "single"}))  # tiny_model's default: the shared join
    with pytest.raises(
        InitFromError, match=r"model tensor 'experts\.join\.0\.weight' \[6, 512, 192\] has no"
    ):
        DrivingPolicy(**tiny_model({"name": "dual_aware"}, join=[]) | _join_layout(), init_from=str(shared))
    # another width: one line naming the tensor and both shapes
    with pytest.raises(InitFromError, match=r"'experts\.join\.2\.weight' \[1, 256, 512\] does not fit"):
        DrivingPolicy(
            **tiny_model(
                {"name": "dual_aware"},
                join=[],
                experts={"name": "gru", "join": [512, 512, 128], "hidden": 128},
            ),
            init_from=str(path),
        )
    # a shared-join SingleExpert into a shared-join mixture: the join as it is
    shared_state = {
        k[len("policy.") :]: v for k, v in torch.load(shared, weights_only=True)["state_dict"].items()
    }
    moe_shared = DrivingPolicy(**tiny_model({"name": "dual_aware"}), init_from=str(shared))
    _assert_every_expert_is(moe_shared, shared_state)
    # a mixture as the source
    moe = tmp_path / "moe.ckpt"
    _save_single_expert(moe, tiny_model({"name": "dual_aware"}))
    with pytest.raises(InitFromError, match=r"not a SingleExpert checkpoint .* with 6 expert\(s\)"):
        DrivingPolicy(**tiny_model({"name": "dual_aware"}), init_from=str(moe))
    # rebuilding to load a checkpoint reads nothing (the file may be gone by then)
    from moedrive.models.encoders import pretrained_weights_disabled

    with pretrained_weights_disabled():
        policy = DrivingPolicy(**tiny_model({"name": "single"}), init_from=str(tmp_path / "gone.ckpt"))
        validate_model_config({**tiny_model({"name": "single"}), "init_from": str(tmp_path / "gone.ckpt")})
    assert policy.init_report is None

"""``moedrive convert tcp``: a Bench2DriveZoo TCP checkpoint -> a moedrive SingleExpert, checked tensor by tensor
and output by output against a re-implementation of the Zoo network (tests/fixtures/tcp/zoo_tcp_model.py)."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest
import torch

from moedrive.cli.main import main as moedrive_main
from moedrive.convert import (
    CONTROL_BRANCH,
    convert_tcp_checkpoint,
    main,
    moedrive_name,
    moedrive_name_inverse,
)

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "tcp"


def load_zoo():
    """The fixture module (loaded by path: tests/fixtures is not a package)."""
    name = "zoo_tcp_model_fixture"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, FIXTURES / "zoo_tcp_model.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


zoo = load_zoo()
REFERENCE = json.loads((FIXTURES / "zoo_tcp_reference.json").read_text())


@pytest.fixture(scope="module")
def zoo_model():
    return zoo.build_zoo_tcp(REFERENCE["seed"])


@pytest.fixture(scope="module")
def converted(zoo_model, tmp_path_factory):
    """The Zoo model saved as the Zoo's Lightning checkpoint, converted once for the module."""
    folder = tmp_path_factory.mktemp("tcp")
    src, dst = folder / "tcp_zoo.ckpt", folder / "tcp_single_expert.ckpt"
    torch.save(zoo.lightning_checkpoint(zoo_model.state_dict()), src)
    conversion = convert_tcp_checkpoint(src, dst)
    return src, dst, conversion


def test_zoo_state_dict_names_and_shapes_are_the_published_ones(zoo_model) -> None:
    """The fixture network has TCP/model.py's 288 tensors (names and shapes recorded in the fixture list), the
    issue's parameter counts, and every name is either mapped to moedrive or in the control branch."""
    recorded = json.loads((FIXTURES / "zoo_tcp_state_dict.json").read_text())
    state = zoo_model.state_dict()
    assert {k: list(v.shape) for k, v in state.items()} == recorded
    assert len(recorded) == 288

    def count(prefixes):
        return sum(p.numel() for n, p in zoo_model.named_parameters() if n.split(".")[0] in prefixes)

    assert count({n.split(".")[0] for n in recorded}) == 26_593_444
    assert count({"perception"}) == 21_797_672
    assert count(set(CONTROL_BRANCH)) == 2_755_320
    assert count({"measurements"}) == 17_792
    assert (
        count({"join_traj", "decoder_traj", "output_traj", "value_branch_traj", "feature_branch_traj"})
        == 1_700_355
    )
    assert count({"speed_branch"}) == 322_305
    trajectory = [n for n in recorded if moedrive_name(n) is not None]
    control = [n for n in recorded if n.split(".")[0] in CONTROL_BRANCH]
    assert len(trajectory) == 248 and len(control) == 40 and not set(trajectory) & set(control)
    assert all(moedrive_name_inverse(moedrive_name(n)) == n for n in trajectory)


def test_converted_names_and_shapes_equal_the_paper_single_expert(converted) -> None:
    from moedrive.convert import target_state_shapes
    from moedrive.inference import load_checkpoint

    _, dst, conversion = converted
    checkpoint = load_checkpoint(dst)
    model = checkpoint["hyper_parameters"]["model"]
    assert model["router"]["name"] == "single" and model["experts"]["join"] == [512, 512, 256]
    assert model["join"] == [] and model["image_encoder"]["backbone"].startswith("resnet34")
    assert model["image_encoder"]["normalize_order"] == "tcp"
    dataset = checkpoint["datamodule_hyper_parameters"]["dataset"]
    assert dataset["camera"] == "tcp_three" and dataset["image_size"] == [256, 900]
    assert checkpoint["moedrive"]["config"]["experiment_name"] == "single_expert"
    assert checkpoint["moedrive"]["config"]["data"]["dataset"]["camera"] == "tcp_three"
    target = target_state_shapes(model)
    state = checkpoint["state_dict"]
    assert {k: list(v.shape) for k, v in state.items()} == {
        f"policy.{k}": list(v.shape) for k, v in target.items()
    }
    assert len(state) == 248
    assert conversion.dropped == sorted(n for n in REFERENCE_NAMES() if n.split(".")[0] in CONTROL_BRANCH)
    assert checkpoint["conversion"]["dropped"] == conversion.dropped
    # spot values: the join's first layer gains the expert axis; the backbone keeps torchvision's names
    src = torch.load(converted[0], weights_only=True)["state_dict"]
    assert torch.equal(state["policy.experts.join.0.weight"][0], src["model.join_traj.0.weight"])
    assert torch.equal(state["policy.experts.value_3.bias"][0], src["model.value_branch_traj.5.bias"])
    assert torch.equal(state["policy.experts.gru_hh.weight"][0], src["model.decoder_traj.weight_hh"])
    assert torch.equal(
        state["policy.image_encoder.backbone.layer3.0.downsample.1.running_var"],
        src["model.perception.layer3.0.downsample.1.running_var"],
    )


def REFERENCE_NAMES() -> list[str]:
    return list(json.loads((FIXTURES / "zoo_tcp_state_dict.json").read_text()))


def _moedrive_outputs(policy, inputs):
    with torch.no_grad():
        batch = dict(inputs)
        out = policy(batch)
        _, image_feature = policy.encode(batch)
        return {
            "pred_wp": out.waypoints,
            "pred_value_traj": out.routed.value,
            "pred_features_traj": out.routed.feature,
            "pred_speed": policy.speed_head(image_feature),
        }


def test_converted_single_expert_reproduces_the_zoo_outputs(zoo_model, converted) -> None:
    """Same seeded inputs: waypoints, value, feature (1536-d) and speed within 1e-5 of the Zoo network (they
    are in fact bit-identical: same layers, same order of operations), and the Zoo network reproduces the
    reference outputs stored when the fixture was written (its weights are regenerated from the seed)."""
    from moedrive.inference import load_policy

    policy, _ = load_policy(converted[1])
    height, width = REFERENCE["image_size"]
    inputs = zoo.seeded_inputs(REFERENCE["batch"], height, width, REFERENCE["input_seed"])
    expected = zoo.zoo_outputs(zoo_model, inputs)
    got = _moedrive_outputs(policy, inputs)
    for key in ("pred_wp", "pred_value_traj", "pred_features_traj", "pred_speed"):
        assert got[key].shape == expected[key].shape, key
        diff = (got[key] - expected[key]).abs().max().item()
        assert diff <= 1e-5, (key, diff)
    assert torch.equal(got["pred_wp"], expected["pred_wp"])
    stored = REFERENCE["outputs"]
    features = expected["pred_features_traj"]
    for value, key, atol in (
        (expected["pred_wp"], "pred_wp", 1e-5),
        (expected["pred_value_traj"].ravel(), "pred_value_traj", 1e-5),
        (expected["pred_speed"].ravel(), "pred_speed", 1e-5),
        (features[:, :8], "pred_features_traj_first8", 1e-5),
        (features.sum(dim=1), "pred_features_traj_sum", 1e-3),
    ):
        reference = torch.tensor(stored[key])
        assert value.shape == reference.shape and torch.allclose(value, reference, rtol=0, atol=atol), key
    # the waypoints are not trivially small: a wrong mapping would show
    assert expected["pred_wp"].abs().max().item() > 0.1


def _save_bad(tmp_path: Path, state: dict, name: str) -> Path:
    path = tmp_path / name
    torch.save(state, path)
    return path


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (
            lambda s: s.pop("model.join_traj.2.bias"),
            r"trajectory-branch tensor 'join_traj\.2\.bias' is missing",
        ),
        (
            lambda s: s.__setitem__("model.output_traj.weight", torch.zeros(3, 256)),
            r"tensor 'output_traj\.weight' has shape \[3, 256\], .* needs \[2, 256\]",
        ),
        (
            lambda s: s.__setitem__("model.perception.fc.weight", torch.zeros(256, 512)),
            r"tensor 'perception\.fc\.weight' has shape \[256, 512\]",
        ),
        (
            lambda s: s.__setitem__("model.extra_head.weight", torch.zeros(2)),
            r"tensor 'extra_head\.weight' \[2\] is neither in TCP's trajectory branch nor in its control branch",
        ),
    ],
    ids=["missing", "reshaped", "reshaped-backbone", "unknown"],
)
def test_a_bad_checkpoint_is_refused_in_one_line(zoo_model, tmp_path, capsys, edit, message) -> None:
    import re

    state = {f"model.{k}": v for k, v in zoo_model.state_dict().items()}
    edit(state)
    src = _save_bad(tmp_path, {"state_dict": state}, "bad.ckpt")
    out = tmp_path / "out.ckpt"
    assert moedrive_main(["convert", "tcp", str(src), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("moedrive: error: ") and str(src) in err[0]
    assert re.search(message, err[0]), err[0]
    assert not out.exists()


def test_bare_state_dict_and_the_cli_listing(zoo_model, tmp_path, capsys) -> None:
    """A bare state dict (no Lightning wrapper, no ``model.`` prefix) converts to the same weights; the command
    lists every dropped control-branch tensor by name."""
    src = _save_bad(tmp_path, dict(zoo_model.state_dict()), "bare.pth")
    out = tmp_path / "bare.ckpt"
    assert main(["tcp", str(src), "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "dropped 40 control-branch tensor(s)" in captured.err
    for name in (
        "decoder_ctrl.weight_ih",
        "action_head.bias",
        "init_att.2.weight",
        "merge.2.bias",
        "wp_att.0.weight",
    ):
        assert f" {name}" in captured.err
    assert "23,838,124 parameters" in captured.out  # the SingleExpert count
    state = torch.load(out, weights_only=True)["state_dict"]
    assert torch.equal(state["policy.speed_head.5.weight"], zoo_model.state_dict()["speed_branch.5.weight"])

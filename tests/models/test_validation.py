"""Config value checks owned by the parts: raised when a part is built, and by validate_model_config before any
backbone is built (the CLI calls it before the Trainer)."""

from __future__ import annotations

import pytest

from moedrive.models.policy import build_policy, validate_model_config
from moedrive.registry import RegistryError
from moedrive.testing import tiny_model


def _paper_layout(router: dict, **experts) -> dict:
    return tiny_model(router, {"name": "gru", "join": [64, 256], **experts}, join=[])


def test_valid_configs_pass_in_both_layouts():
    validate_model_config(tiny_model({"name": "dual_aware"}), [32, 64])
    validate_model_config(_paper_layout({"name": "topk"}), [32, 64])
    validate_model_config(_paper_layout({"name": "single"}))  # without the data's image size


@pytest.mark.parametrize(
    ("model", "message"),
    [
        (tiny_model({"name": "dual_aware", "tau": -1.0}), r"model.router.tau=-1.0: must be >= 0"),
        (
            _paper_layout({"name": "single"}, num_waypoints=0),
            r"model.experts.num_waypoints=0: must be a positive",
        ),
        (tiny_model({"name": "topk", "num_experts": 3, "k": 4}), r"model.router.k=4"),
        (tiny_model({"name": "single"}, {"name": "gru", "hidden": 128}), r"model.experts.hidden=128: .* 256"),
        (_paper_layout({"name": "single"}, join=[64, 128]), r"model.experts.hidden=256: .* 128"),
        (tiny_model({"name": "single"}, join=[64, 0]), r"model.join=\[64, 0\]"),
        (tiny_model({"name": "single"}, {"name": "lora", "rank": 0}), r"model.experts.rank=0"),
    ],
)
def test_bad_values_raise_naming_the_key_before_and_at_build(model, message):
    with pytest.raises(ValueError, match=message):
        validate_model_config(model)
    with pytest.raises(ValueError, match=message):
        build_policy(model)


def test_image_size_is_checked_against_the_backbone():
    with pytest.raises(
        ValueError, match=r"data.dataset.image_size=\[16, 64\].*'test_resnet'.*at least 32x32"
    ):
        validate_model_config(tiny_model({"name": "single"}), [16, 64])
    # with the data's size, the paper layout's planner width follows from the encoder's real output
    validate_model_config(_paper_layout({"name": "dual_aware"}), [32, 64])


def test_unknown_names_and_keys_are_refused():
    with pytest.raises(RegistryError, match="has no option"):
        validate_model_config(tiny_model({"name": "dual_aware", "thau": 0.3}))
    with pytest.raises(ValueError, match="unknown key"):
        validate_model_config({**tiny_model({"name": "single"}), "joins": []})


def test_summary_cli_reports_a_bad_value_in_one_line(capsys):
    from moedrive.cli.summary import main

    assert main(["experiment=geminus", "model.router.tau=-1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "model.router.tau=-1.0: must be >= 0" in err


def test_loading_a_checkpoint_does_not_fetch_pretrained_weights(tmp_path):
    import torch

    from moedrive.training.module import MoEDriveModule

    model = tiny_model({"name": "single"})
    torch.manual_seed(0)
    module = MoEDriveModule(model=model)
    path = tmp_path / "tiny.ckpt"
    torch.save(
        {
            "state_dict": module.state_dict(),
            "hyper_parameters": {
                "model": {
                    **model,
                    "image_encoder": {
                        **model["image_encoder"],
                        "pretrained": True,
                        "weights_path": str(tmp_path / "gone.pth"),
                    },
                },
                "loss": {},
                "optimizer": {},
                "runtime": {},
            },
            "pytorch-lightning_version": "2.4.0",
        },
        path,
    )
    loaded = MoEDriveModule.load_from_checkpoint(path, weights_only=True)  # neither the file nor the hub
    for (name, want), got in zip(module.state_dict().items(), loaded.state_dict().values()):
        assert torch.equal(got, want), name


def test_weights_that_cannot_be_had_fail_before_anything_is_built(tmp_path, monkeypatch):
    from moedrive.errors import UserError

    missing = tiny_model({"name": "single"})
    missing["image_encoder"]["weights_path"] = str(tmp_path / "resnet34.pth")
    with pytest.raises(UserError, match=r"model.image_encoder.weights_path=.*resnet34.pth'?: no such file"):
        validate_model_config(missing)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr("huggingface_hub.try_to_load_from_cache", lambda *a, **k: None)
    offline = tiny_model({"name": "single"})
    offline["image_encoder"]["pretrained"] = True
    with pytest.raises(
        UserError,
        match=r"weights_path=/path/test_resnet.pth .* or train from scratch with model.image_encoder.pretrained=false",
    ) as info:
        validate_model_config(offline)
    assert "\n" not in str(info.value)

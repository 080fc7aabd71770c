from __future__ import annotations

import pytest
import torch
from safetensors.torch import save_file

from moedrive.models.encoders import TimmImageEncoder, TimmImageEncoderConfig, WeightsLoadError


def _encoder(**kw) -> TimmImageEncoder:
    return TimmImageEncoder(TimmImageEncoderConfig(backbone="test_resnet", num_features=16, **kw)).eval()


@pytest.mark.parametrize("fmt", ["pth", "safetensors", "lightning"])
def test_backbone_weights_load_from_a_local_file(tmp_path, fmt):
    torch.manual_seed(1)
    source = _encoder()
    state = source.backbone.state_dict()
    path = tmp_path / f"weights.{'safetensors' if fmt == 'safetensors' else 'pth'}"
    if fmt == "safetensors":
        save_file({k: v.contiguous() for k, v in state.items()}, str(path))
    elif fmt == "lightning":  # a moedrive checkpoint: strip the module prefix
        torch.save({"state_dict": {f"policy.image_encoder.backbone.{k}": v for k, v in state.items()}}, path)
    else:
        torch.save(state, path)
    torch.manual_seed(2)
    prefix = "policy.image_encoder.backbone." if fmt == "lightning" else ""
    loaded = _encoder(weights_path=str(path), strip_prefix=prefix)
    image = torch.randint(0, 256, (2, 3, 32, 64), dtype=torch.uint8)
    with torch.no_grad():
        assert torch.equal(loaded(image), source(image))
        assert not torch.equal(_encoder()(image), source(image))  # fresh init differs


def test_imagenet_style_file_with_other_classifier_still_loads_backbone(tmp_path):
    import timm

    imagenet = timm.create_model("test_resnet", num_classes=1000)
    torch.save(imagenet.state_dict(), tmp_path / "imagenet.pth")
    encoder = TimmImageEncoder(
        TimmImageEncoderConfig(
            backbone="test_resnet", num_features=1000, weights_path=str(tmp_path / "imagenet.pth")
        )
    )
    assert torch.equal(encoder.backbone.fc.weight, imagenet.fc.weight)
    # a smaller feature keeps the ImageNet trunk and a fresh classifier of its own size
    smaller = TimmImageEncoder(
        TimmImageEncoderConfig(
            backbone="test_resnet", num_features=16, weights_path=str(tmp_path / "imagenet.pth")
        )
    )
    assert smaller.backbone.fc.weight.shape == (16, imagenet.fc.in_features)
    assert torch.equal(smaller.backbone.conv1[0].weight, imagenet.conv1[0].weight)


def test_bad_weights_give_clear_errors(tmp_path):
    with pytest.raises(WeightsLoadError, match="does not exist"):
        _encoder(weights_path=str(tmp_path / "missing.pth"))
    torch.save({"conv.weight": torch.zeros(1)}, tmp_path / "other.pth")
    with pytest.raises(WeightsLoadError, match="do not fit timm backbone 'test_resnet'"):
        _encoder(weights_path=str(tmp_path / "other.pth"))
    with pytest.raises(ValueError, match=r"model.image_encoder.backbone='resnet3': unknown timm backbone"):
        TimmImageEncoder(TimmImageEncoderConfig(backbone="resnet3"))


def test_a_file_of_another_architecture_is_refused_naming_the_file(tmp_path):
    state = _encoder().backbone.state_dict()
    key = next(k for k, v in state.items() if v.dim() == 4)
    state[key] = torch.zeros(3, 3, 1, 1)  # a conv of another shape: the file is not this backbone's
    path = tmp_path / "resnet_other.pth"
    torch.save(state, path)
    with pytest.raises(
        WeightsLoadError, match=r"resnet_other\.pth.*do not fit timm backbone 'test_resnet'.*shapes"
    ):
        _encoder(weights_path=str(path), pretrained=True)


def test_pretrained_with_a_local_file_reads_the_file_and_never_the_network(tmp_path, monkeypatch):
    torch.manual_seed(3)
    source = _encoder()
    path = tmp_path / "test_resnet.safetensors"
    save_file({k: v.contiguous() for k, v in source.backbone.state_dict().items()}, str(path))
    monkeypatch.setattr(
        "moedrive.models.encoders.check_pretrained_available",
        lambda *a, **k: pytest.fail("a local weights file must not need the network"),
    )
    loaded = _encoder(pretrained=True, weights_path=str(path))
    for (name, want), got in zip(source.backbone.state_dict().items(), loaded.backbone.state_dict().values()):
        assert torch.equal(got, want), name


def test_offline_pretrained_without_a_file_stops_with_one_line_saying_how(monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr("huggingface_hub.try_to_load_from_cache", lambda *a, **k: None)
    with pytest.raises(WeightsLoadError) as info:
        _encoder(pretrained=True)
    message = str(info.value)
    assert "\n" not in message
    assert "model.image_encoder.weights_path=/path/test_resnet.pth" in message
    assert "model.image_encoder.pretrained=false" in message
    # unreachable host (no HF_HUB_OFFLINE): the same line after one quick connection attempt, not timm's retries
    monkeypatch.delenv("HF_HUB_OFFLINE")
    monkeypatch.setattr(
        "socket.create_connection",
        lambda *a, **k: (_ for _ in ()).throw(OSError("Name or service not known")),
    )
    with pytest.raises(WeightsLoadError, match="unreachable.*weights_path="):
        _encoder(pretrained=True)


def test_weights_are_skipped_when_they_come_from_elsewhere(tmp_path):
    from moedrive.models.encoders import pretrained_weights_disabled

    with pretrained_weights_disabled():  # a checkpoint will overwrite them; a parameter count needs none
        encoder = _encoder(pretrained=True, weights_path=str(tmp_path / "not_there.pth"))
    assert encoder.out_dim == 16
    with pytest.raises(WeightsLoadError, match="does not exist"):  # outside the block the file is read again
        _encoder(weights_path=str(tmp_path / "not_there.pth"))


def test_paper_presets_ask_for_imagenet_and_the_cpu_presets_do_not():
    from moedrive.cli.composition import compose
    from moedrive.cli.config_groups import register_parts_with_hydra

    register_parts_with_hydra()
    paper = compose(["experiment=geminus", "model/image_encoder=resnet34"]).model.image_encoder
    assert paper.pretrained is True and paper.backbone == "resnet34.tv_in1k"
    for data in (
        "synthetic",
        "embedded",
    ):  # the CPU presets train from scratch (their YAML keeps the default)
        assert compose(["experiment=geminus", f"data={data}"]).model.image_encoder.pretrained is False


def test_image_size_is_checked_against_the_backbone_without_building_it():
    from moedrive.models.encoders import backbone_min_image_size, check_image_size

    cfg = TimmImageEncoderConfig(backbone="test_resnet", num_features=16)
    assert backbone_min_image_size("test_resnet") == 32 == backbone_min_image_size("resnet34")
    assert check_image_size(cfg, [32, 64]) == 16
    with pytest.raises(ValueError, match=r"data.dataset.image_size=\[16, 64\].*at least 32x32"):
        check_image_size(cfg, [16, 64])
    fixed = TimmImageEncoderConfig(backbone="vit_tiny_patch16_224", num_features=8)
    with pytest.raises(ValueError, match="does not take this size"):
        check_image_size(fixed, [64, 64])


def test_image_is_imagenet_normalised_inside_the_encoder():
    encoder = _encoder()
    mean = torch.tensor([0.485, 0.456, 0.406]) * 255
    image = mean.view(1, 3, 1, 1).expand(1, 3, 8, 8).round().to(torch.uint8)
    normalised = (image.float() - encoder.mean) / encoder.std
    assert normalised.abs().max() < 0.01

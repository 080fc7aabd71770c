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
    with pytest.raises(ValueError, match="unknown timm backbone 'resnet3'"):
        TimmImageEncoder(TimmImageEncoderConfig(backbone="resnet3"))


def test_image_is_imagenet_normalised_inside_the_encoder():
    encoder = _encoder()
    mean = torch.tensor([0.485, 0.456, 0.406]) * 255
    image = mean.view(1, 3, 1, 1).expand(1, 3, 8, 8).round().to(torch.uint8)
    normalised = (image.float() - encoder.mean) / encoder.std
    assert normalised.abs().max() < 0.01

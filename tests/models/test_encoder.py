"""Tests for ``ttp.models.encoder`` (ResNet-18 to a 4 x 4 x 256 map).

References: torchvision's ``resnet18`` parameter names (spelled out here: torchvision is not
installed), and ImageNet normalisation applied by hand.
"""

from __future__ import annotations

import pytest
import torch

from ttp.geometry import ShapeError
from ttp.models.encoder import ResNet18Encoder

#: torchvision resnet18's trunk parameter names per block (layer1.0 ... layer4.1)
_BLOCK = ("conv1.weight", "bn1.weight", "bn1.bias", "conv2.weight", "bn2.weight", "bn2.bias")


@pytest.mark.parametrize("size", [32, 64, 100])
def test_output_shape(size: int) -> None:
    torch.manual_seed(0)
    encoder = ResNet18Encoder(width=4)
    assert encoder(torch.rand(2, 3, size, size)).shape == (2, 256, 4, 4)


def test_options_and_dtype() -> None:
    torch.manual_seed(0)
    encoder = ResNet18Encoder(out_channels=8, width=4, output_size=2).double()
    out = encoder(torch.rand(2, 3, 32, 32, dtype=torch.float64))
    assert out.shape == (2, 8, 2, 2) and out.dtype == torch.float64
    assert encoder.out_channels == 8 and encoder.output_size == 2


def test_torchvision_parameter_names() -> None:
    names = set(ResNet18Encoder(width=4).trunk.state_dict())
    assert {"conv1.weight", "bn1.weight", "bn1.running_mean"} <= names
    for layer in range(1, 5):
        for block in range(2):
            assert {f"layer{layer}.{block}.{p}" for p in _BLOCK} <= names
    assert "layer2.0.downsample.0.weight" in names and "layer1.0.downsample.0.weight" not in names


def test_load_trunk_round_trip(tmp_path) -> None:
    torch.manual_seed(0)
    source = ResNet18Encoder(width=64)
    state = dict(source.trunk.state_dict())
    state["fc.weight"] = torch.zeros(1000, 512)  # torchvision's head, ignored
    path = tmp_path / "resnet18.pth"
    torch.save(state, path)
    torch.manual_seed(1)
    target = ResNet18Encoder(pretrained=path)
    for key, value in source.trunk.state_dict().items():
        assert torch.equal(target.trunk.state_dict()[key], value), key


def test_normalisation_is_inside() -> None:
    torch.manual_seed(0)
    encoder = ResNet18Encoder(width=4).eval()
    image = torch.rand(1, 3, 32, 32)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    x = (image - mean) / std
    for name in ("conv1", "bn1", "relu", "maxpool", "layer1", "layer2", "layer3", "layer4"):
        x = encoder.trunk[name](x)
    torch.testing.assert_close(encoder(image), encoder.reduce(x))


def test_errors(tmp_path) -> None:
    with pytest.raises(ValueError, match="width"):
        ResNet18Encoder(width=0)
    with pytest.raises(ValueError, match="pretrained: weights need width=64"):
        ResNet18Encoder(width=16, pretrained=tmp_path / "x.pth")
    bad = tmp_path / "bad.pth"
    torch.save({"conv1.weight": torch.zeros(64, 3, 7, 7)}, bad)
    with pytest.raises(ValueError, match="is not a resnet18 state dict"):
        ResNet18Encoder(pretrained=bad)
    with pytest.raises(ShapeError, match="image"):
        ResNet18Encoder(width=4)(torch.rand(2, 1, 32, 32))


CHANNELS_LAST_SCRIPT = """
import torch
torch.set_num_threads(1)
from ttp.models.encoder import ResNet18Encoder
torch.manual_seed(0)
encoder = ResNet18Encoder(width=4)
image = torch.rand(8, 32, 32, 3).permute(0, 3, 1, 2)  # channels-last, like a permuted render
reference = ResNet18Encoder(width=4)
reference.load_state_dict(encoder.state_dict())
for _ in range(4):
    encoder(image).square().sum().backward()
out, expected = encoder(image), reference(image.contiguous())
assert torch.allclose(out, expected, atol=1e-5), (out - expected).abs().max()
print("ok")
"""


def test_channels_last_input_is_safe_with_one_thread() -> None:
    """oneDNN's convolution backward on channels-last inputs with few channels corrupted the
    heap with one thread (a crash a few steps later); the encoder makes its input contiguous.
    Run in a subprocess: the failure is the death of the process."""
    import subprocess
    import sys

    result = subprocess.run(
        [sys.executable, "-c", CHANNELS_LAST_SCRIPT],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert result.returncode == 0 and result.stdout.strip() == "ok", result.stderr[-2000:]


def _trained_encoder(width: int = 8) -> ResNet18Encoder:
    """An encoder whose batch norms hold non-trivial affine parameters and statistics."""
    torch.manual_seed(0)
    encoder = ResNet18Encoder(width=width)
    with torch.no_grad():
        for module in encoder.modules():
            if isinstance(module, torch.nn.BatchNorm2d):
                module.weight.uniform_(0.5, 1.5)
                module.bias.uniform_(-0.2, 0.2)
        for _ in range(3):  # running statistics from data
            encoder(torch.rand(4, 3, 64, 64))
    return encoder.eval()


@pytest.mark.parametrize("channels_last", [True, False])
def test_for_inference_matches_the_encoder(channels_last: bool) -> None:
    encoder = _trained_encoder()
    fast = encoder.for_inference(channels_last=channels_last)
    image = torch.rand(3, 3, 64, 64)
    with torch.no_grad():
        expected, got = encoder(image), fast(image)
        torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-5)
        for name, x in fast.trunk_features(image).items():
            torch.testing.assert_close(x, encoder.trunk_features(image)[name], rtol=1e-4, atol=1e-5)
    assert got.is_contiguous() and got.dtype == torch.float32
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fast.modules())
    assert not any(p.requires_grad for p in fast.parameters())
    # the original keeps its norms and its gradients
    assert sum(isinstance(m, torch.nn.BatchNorm2d) for m in encoder.modules()) == 20
    assert all(p.requires_grad for p in encoder.parameters())


def test_for_inference_bfloat16_is_close_in_float32() -> None:
    encoder = _trained_encoder()
    fast = encoder.for_inference(bfloat16=True)
    image = torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        expected, got = encoder(image), fast(image)
    assert got.dtype == torch.float32
    relative = float((got - expected).norm() / expected.norm())
    assert 0 < relative < 3e-2, relative  # bfloat16 keeps 8 bits of mantissa


def test_for_inference_errors() -> None:
    fast = _trained_encoder().for_inference()
    with pytest.raises(RuntimeError, match="train: this is an inference copy"):
        fast.train()
    fast.eval()  # eval stays allowed
    with pytest.raises(ValueError, match="already an inference copy"):
        fast.for_inference()
    with pytest.raises(TypeError, match="channels_last: expected a bool"):
        _trained_encoder().for_inference(channels_last=1)
    with pytest.raises(TypeError, match="bfloat16: expected a bool"):
        _trained_encoder().for_inference(bfloat16="yes")


def test_for_inference_refuses_gradients_and_float64_bfloat16() -> None:
    fast = _trained_encoder().for_inference()
    image = torch.rand(1, 3, 32, 32, requires_grad=True)
    with pytest.raises(RuntimeError, match="image: an inference copy"):
        fast(image)
    with torch.no_grad():  # no gradient wanted: fine
        assert fast(image).shape == (1, 256, 4, 4)
    double = _trained_encoder().double()
    with pytest.raises(ValueError, match="bfloat16: needs a float32 encoder"):
        double.for_inference(bfloat16=True)
    fast64 = double.for_inference()
    image64 = torch.rand(1, 3, 32, 32, dtype=torch.float64)
    with torch.no_grad():
        torch.testing.assert_close(fast64(image64), double(image64), rtol=1e-10, atol=1e-12)


def test_a_plain_encoder_leaves_the_callers_autocast_alone() -> None:
    """Only an inference copy with ``bfloat16`` opens an autocast region: a plain encoder runs
    under the caller's, and on devices autocast does not know (``meta``)."""
    encoder = ResNet18Encoder(width=4).eval()
    seen = []
    hook = encoder.trunk["conv1"].register_forward_hook(lambda m, i, o: seen.append(o.dtype))
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        encoder(torch.rand(1, 3, 32, 32))
    hook.remove()
    assert seen == [torch.bfloat16]
    meta = ResNet18Encoder(width=4).to("meta")
    assert meta(torch.rand(1, 3, 64, 64, device="meta")).shape == (1, 256, 4, 4)

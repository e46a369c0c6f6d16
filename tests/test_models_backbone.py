"""Image branch: output at input resolution, normalisation, ImageNet weights from a torchvision-format file."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from ragno.errors import CheckpointError, DataError
from ragno.models.backbones import IMAGENET_MEAN, IMAGENET_STD, ResNet18FPN, imagenet_state_dict, load_imagenet_weights
from ragno.models.fpn import FPNCore


def torchvision_resnet18_state(seed: int = 0) -> dict[str, torch.Tensor]:
    """Random tensors under torchvision resnet18's state-dict names and shapes (written out here)."""
    g = torch.Generator().manual_seed(seed)
    sd: dict[str, torch.Tensor] = {}

    def conv(name: str, c_out: int, c_in: int, k: int) -> None:
        sd[f"{name}.weight"] = torch.randn(c_out, c_in, k, k, generator=g)

    def bn(name: str, c: int) -> None:
        sd[f"{name}.weight"] = torch.rand(c, generator=g)
        sd[f"{name}.bias"] = torch.randn(c, generator=g)
        sd[f"{name}.running_mean"] = torch.randn(c, generator=g)
        sd[f"{name}.running_var"] = torch.rand(c, generator=g) + 0.5
        sd[f"{name}.num_batches_tracked"] = torch.tensor(12345)

    conv("conv1", 64, 3, 7)
    bn("bn1", 64)
    c_in = 64
    for i, c in enumerate((64, 128, 256, 512), start=1):
        for j in range(2):
            ci = c_in if j == 0 else c
            conv(f"layer{i}.{j}.conv1", c, ci, 3)
            bn(f"layer{i}.{j}.bn1", c)
            conv(f"layer{i}.{j}.conv2", c, c, 3)
            bn(f"layer{i}.{j}.bn2", c)
            if j == 0 and i > 1:
                conv(f"layer{i}.0.downsample.0", c, ci, 1)
                bn(f"layer{i}.0.downsample.1", c)
        c_in = c
    sd["fc.weight"] = torch.randn(1000, 512, generator=g)
    sd["fc.bias"] = torch.randn(1000, generator=g)
    assert len(sd) == 122  # torchvision's resnet18().state_dict() has 122 entries
    return sd


def test_output_at_input_resolution() -> None:
    net = ResNet18FPN(width=16)
    assert net(torch.rand(2, 3, 64, 96)).shape == (2, 16, 64, 96)
    assert net(torch.rand(1, 3, 63, 95)).shape == (1, 16, 63, 95)  # sizes not divisible by 4 or 32
    assert net.out_channels == 16
    assert net.core.out_channels == (64, 32, 16) and net.head.out_channels == 16


def test_normalisation_and_padding() -> None:
    net = ResNet18FPN(width=16)
    mean, std = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    z = torch.tensor([1.0, 2.0, -1.0]).view(1, 3, 1, 1)
    images = (mean + std * z).expand(2, 3, 4, 6)  # per channel +1, +2, -1 standard deviations
    x = net.normalize(images, torch.tensor([[4, 6], [2, 3]]))
    torch.testing.assert_close(x[0], z[0].expand(3, 4, 6))
    torch.testing.assert_close(x[1, :, :2, :3], z[0].expand(3, 2, 3))
    assert torch.all(x[1, :, 2:] == 0) and torch.all(x[1, :, :, 3:] == 0)  # padding -> 0, the mean colour


@pytest.mark.parametrize("scale", [1.0, 0.5, 0.37])
def test_network_input_is_normalise_then_resize(scale: float) -> None:
    """The cheaper order (resize the raw images, normalise at the small size) gives what normalising
    the full images, zeroing their padding and then resizing gives, padded batches included."""
    import torch.nn.functional as F

    torch.manual_seed(3)
    net = ResNet18FPN(width=8, input_scale=scale)
    sizes = torch.tensor([[94, 310], [71, 203], [94, 150]])
    images = torch.rand(3, 3, 94, 310)
    images = images * net._real(images, sizes)[0][:, None, :, None] * net._real(images, sizes)[1][:, None, None, :]
    for sz in (sizes, None):
        ref = net.normalize(images, sz)
        if scale != 1.0:
            ref = F.interpolate(ref, size=net.scaled_size(images), mode="bilinear", align_corners=False, antialias=True)
        got = net.network_input(images, sz)
        assert got.shape == ref.shape
        torch.testing.assert_close(got, ref, rtol=0, atol=2e-6)
    if scale != 1.0:  # the padding's effect reaches into the resized image's border, as the reference's does
        assert not torch.allclose(net.network_input(images, sizes)[1], net.network_input(images, None)[1], atol=1e-3)


def test_imagenet_names_map_onto_core(tmp_path: Path) -> None:
    sd = torchvision_resnet18_state()
    path = tmp_path / "resnet18.pth"
    torch.save(sd, path)
    net = ResNet18FPN(width=64, weights=path)
    core = net.core
    assert torch.equal(core.base[0].weight, sd["conv1.weight"])
    assert torch.equal(core.base[1].running_var, sd["bn1.running_var"])
    assert torch.equal(core.res1[0].conv1.weight, sd["layer1.0.conv1.weight"])
    assert torch.equal(core.res3[1].bn2.bias, sd["layer3.1.bn2.bias"])
    assert torch.equal(core.res4[0].downsample[0].weight, sd["layer4.0.downsample.0.weight"])
    assert torch.equal(core.res2[0].downsample[1].running_mean, sd["layer2.0.downsample.1.running_mean"])
    mapped = imagenet_state_dict(sd)
    own = core.state_dict()
    assert len(mapped) == 120  # all but fc.weight, fc.bias
    assert all(torch.equal(own[k], v) for k, v in mapped.items())
    assert set(own) - set(mapped) == {f"lateral{s}.{p}" for s in (16, 8, 4) for p in ("weight", "bias")}


def test_wrapped_state_dict(tmp_path: Path) -> None:
    path = tmp_path / "ckpt.pth"
    torch.save({"state_dict": torchvision_resnet18_state(1)}, path)
    core = FPNCore(3, 64)
    load_imagenet_weights(core, path)
    assert torch.equal(core.base[0].weight, torchvision_resnet18_state(1)["conv1.weight"])


def test_imagenet_errors(tmp_path: Path) -> None:
    sd = torchvision_resnet18_state()
    good = tmp_path / "good.pth"
    torch.save(sd, good)
    with pytest.raises(CheckpointError, match="shapes do not fit.*width=64"):
        ResNet18FPN(width=16, weights=good)
    missing = tmp_path / "missing.pth"
    torch.save({k: v for k, v in sd.items() if not k.startswith("layer4.1.")}, missing)
    with pytest.raises(CheckpointError, match=r"missing.pth: resnet18 entries missing for \['res4.1."):
        ResNet18FPN(weights=missing)
    odd = tmp_path / "odd.pth"
    torch.save({**sd, "head.weight": torch.zeros(1)}, odd)
    with pytest.raises(CheckpointError, match=r"odd.pth: not a torchvision resnet18 state dict, unknown keys \['head.weight'\]"):
        ResNet18FPN(weights=odd)
    with pytest.raises(CheckpointError, match="no file"):
        ResNet18FPN(weights=tmp_path / "nowhere.pth")
    junk = tmp_path / "junk.pth"
    junk.write_text("not a checkpoint")
    with pytest.raises(CheckpointError, match="cannot read"):
        ResNet18FPN(weights=junk)


def test_bad_images() -> None:
    with pytest.raises(DataError, match=r"\[B, 3, H, W\]"):
        ResNet18FPN(width=8)(torch.rand(1, 1, 32, 32))

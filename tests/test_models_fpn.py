"""FPN core and head: the paper's layer shapes, any input size, the head's merge."""

from __future__ import annotations

import math

import pytest
import torch

from ragno.models.fpn import BasicBlock, FPNCore, FPNHead


def test_paper_shapes_on_256_image() -> None:
    core = FPNCore(3, 64).eval()
    x = torch.rand(1, 3, 256, 256)
    with torch.no_grad():
        r1, r2, r3, r4 = core.stages(x)
        out16, out8, out4 = core(x)
    assert r1.shape == (1, 64, 64, 64)
    assert r2.shape == (1, 128, 32, 32)
    assert r3.shape == (1, 256, 16, 16)
    assert r4.shape == (1, 512, 8, 8)
    assert out16.shape == (1, 256, 16, 16)
    assert out8.shape == (1, 128, 32, 32)
    assert out4.shape == (1, 64, 64, 64)
    base_conv = core.base[0]
    assert (base_conv.in_channels, base_conv.out_channels, base_conv.kernel_size, base_conv.stride, base_conv.padding) == (
        3,
        64,
        (7, 7),
        (2, 2),
        (3, 3),
    )
    pool = core.base[3]
    assert (pool.kernel_size, pool.stride, pool.padding) == (3, 2, 1)
    laterals = [(m.in_channels, m.out_channels, m.kernel_size) for m in (core.lateral16, core.lateral8, core.lateral4)]
    assert laterals == [(768, 256, (1, 1)), (384, 128, (1, 1)), (192, 64, (1, 1))]
    assert core.out_channels == (256, 128, 64)


def test_bev_core_base_and_resnet18_blocks() -> None:
    core = FPNCore(64, 64)
    assert core.base[0].weight.shape == (64, 64, 7, 7)
    for stage in (core.res1, core.res2, core.res3, core.res4):
        assert len(stage) == 2 and all(isinstance(b, BasicBlock) for b in stage)
    assert core.res1[0].downsample is None
    assert core.res2[0].downsample is not None and core.res2[0].conv1.stride == (2, 2)
    assert core.res2[1].downsample is None


@pytest.mark.parametrize("hw", [(64, 64), (75, 100), (48, 48), (33, 47)])
def test_any_size_width_16(hw: tuple[int, int]) -> None:
    core = FPNCore(3, 16)
    h, w = hw
    out16, out8, out4 = core(torch.rand(2, 3, h, w))
    for _ in range(2):  # Base: conv stride 2 and max pool stride 2 round up
        h, w = math.ceil(h / 2), math.ceil(w / 2)
    assert out4.shape == (2, 16, h, w)
    assert out8.shape == (2, 32, math.ceil(h / 2), math.ceil(w / 2))
    assert out16.shape == (2, 64, math.ceil(h / 4), math.ceil(w / 4))


def test_head_layers_and_output_size() -> None:
    head = FPNHead((256, 128, 64), 3, hidden=64, merge="max")
    shapes = [(b[0].weight.shape, b[2].weight.shape) for b in head.branches]
    assert shapes == [((64, 256, 3, 3), (3, 64, 1, 1)), ((64, 128, 3, 3), (3, 64, 1, 1)), ((64, 64, 3, 3), (3, 64, 1, 1))]
    pyramid = [torch.rand(2, 256, 4, 5), torch.rand(2, 128, 8, 10), torch.rand(2, 64, 16, 20)]
    assert head(pyramid).shape == (2, 3, 16, 20)


@pytest.mark.parametrize("merge", ["max", "softmax"])
def test_head_merges_scales(merge: str) -> None:
    # zero weights: each scale outputs its final bias (1, 2, 3), so the head outputs merge(1, 2, 3)
    head = FPNHead((8, 4, 2), 1, hidden=4, merge=merge)
    with torch.no_grad():
        for value, branch in zip((1.0, 2.0, 3.0), head.branches):
            for p in branch.parameters():
                p.zero_()
            branch[2].bias.fill_(value)
    out = head([torch.rand(1, 8, 2, 2), torch.rand(1, 4, 4, 4), torch.rand(1, 2, 8, 8)])
    e = [math.exp(v) for v in (1, 2, 3)]
    expected = 3.0 if merge == "max" else sum(w * v for w, v in zip(e, (1, 2, 3))) / sum(e)
    torch.testing.assert_close(out, torch.full((1, 1, 8, 8), expected))


def test_head_prior_bias_and_wrong_scale_count() -> None:
    head = FPNHead((8, 4, 2), 3, hidden=4, prior_bias=-4.0)
    assert all(torch.all(b[2].bias == -4.0) for b in head.branches)
    assert all(b[2].weight.std() < 0.05 for b in head.branches)
    with pytest.raises(ValueError, match="expects 3 maps"):
        head([torch.rand(1, 8, 2, 2)])


@pytest.mark.parametrize("width", [16, 64])
def test_top_down_outputs_keep_the_scale_of_the_stages(width: int) -> None:
    """The top-down 1x1 convolutions have no normalisation after them: at initialisation each output
    must keep the scale of its inputs (the stages' BatchNorm-ReLU maps, RMS ~1). The legacy init
    (Kaiming fan out, ReLU gain) multiplied the variance by ~6 per level: out4 started at RMS ~12,
    its heads' inputs and gradients with it, and the offsets (dx, dy) were never learned."""
    torch.manual_seed(0)
    x = torch.randn(2, width, 128, 128)
    core = FPNCore(width, width).train()
    with torch.no_grad():
        stages = core.stages(x)
        outs = core(x)
    rms_in = max(float(s.pow(2).mean().sqrt()) for s in stages)
    for name, out in zip(("out16", "out8", "out4"), outs):
        rms = float(out.pow(2).mean().sqrt())
        assert rms < 2.0 * rms_in, f"{name}: RMS {rms:.2f} against the stages' {rms_in:.2f}"
    core.init_laterals("legacy")
    with torch.no_grad():
        legacy = core(x)
    assert float(legacy[2].pow(2).mean().sqrt()) > 4.0 * rms_in  # the defect the test guards against
    with pytest.raises(ValueError, match="scheme"):
        core.init_laterals("xavier")


@pytest.mark.parametrize("base_stride", [4, 2, 1])
def test_base_stride_sets_the_strides_of_every_map(base_stride: int) -> None:
    core = FPNCore(8, width=8, base_stride=base_stride)
    x = torch.randn(1, 8, 64, 64)
    out16, out8, out4 = core(x)
    s = base_stride  # out4 is at the Base's stride, each coarser map twice the one below
    assert out4.shape[-2:] == (64 // s, 64 // s)
    assert out8.shape[-2:] == (64 // (2 * s), 64 // (2 * s)) and out16.shape[-2:] == (64 // (4 * s), 64 // (4 * s))
    pools = [m for m in core.base if isinstance(m, torch.nn.MaxPool2d)]
    assert len(pools) == (1 if base_stride == 4 else 0)
    with pytest.raises(ValueError, match="base_stride must be 1, 2 or 4"):
        FPNCore(8, width=8, base_stride=3)


def test_strided_1x1_equals_the_strided_convolution():
    """``Strided1x1`` (the projection of narrow residual blocks) computes nn.Conv2d(c, c', 1, 2)'s output and
    gradients, for odd and even sizes and channels-last inputs."""
    from ragno.models.fpn import BasicBlock, Strided1x1

    torch.manual_seed(0)
    for h, w in ((9, 7), (10, 8)):
        ref, ours = torch.nn.Conv2d(8, 16, 1, 2, bias=False), Strided1x1(8, 16, 2)
        ours.weight.data.copy_(ref.weight.data)
        x = torch.randn(2, 8, h, w).to(memory_format=torch.channels_last).requires_grad_()
        up = torch.randn(2, 16, (h + 1) // 2, (w + 1) // 2)
        a, b = ref(x), ours(x)
        assert a.shape == b.shape and torch.allclose(a, b, atol=1e-6)
        ga = torch.autograd.grad((a * up).sum(), (x, ref.weight))
        gb = torch.autograd.grad((b * up).sum(), (x, ours.weight))
        assert all(torch.allclose(p, q, atol=1e-5) for p, q in zip(ga, gb))
    assert isinstance(BasicBlock(8, 16, 2).downsample[0], Strided1x1)  # narrow: the workaround
    wide = BasicBlock(16, 32, 2).downsample[0]
    assert type(wide) is torch.nn.Conv2d and wide.stride == (2, 2)  # every scale's width: as it was

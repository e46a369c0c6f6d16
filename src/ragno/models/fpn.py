"""The FPN core and FPN head shared by the image branch and the BEV branch (PAPER.md "Network").

FPNCore (``width`` w; the paper's w = 64):
    Base = Conv2D(c_in, w, 7, 2, 3) + BatchNorm + ReLU + MaxPool(3, 2, 1)            -> 1/4
    Res1..Res4 = ResNet18 stages, 2 BasicBlocks each: w, 2w, 4w, 8w channels at strides 4, 8, 16, 32
    out16 = Conv1x1(12w -> 4w)(concat(up2(Res4), Res3))
    out8  = Conv1x1(6w -> 2w)(concat(up2(out16), Res2))
    out4  = Conv1x1(3w -> w)(concat(up2(out8), Res1))

FPNHead: per scale Conv3x3(c_dim, w) -> ReLU -> Conv1x1(w, c_task); the three outputs are resized to
out4's size (bilinear) and merged (``merge.py``).

Decisions:
* "up2" is nearest-neighbour upsampling (as in the FPN paper) to the skip's exact size, so any input
  size works: with H not divisible by 32 the stride-2 layers round up and 2x the coarser map can be
  one row larger than the skip.
* The top-down 1x1 convolutions are linear (the paper names no activation after them).
* A ReLU sits between the head's 3x3 and 1x1 convolutions: without it the two convolutions would be
  one linear 3x3 convolution (CenterNet's heads have the same ReLU).
* With fewer than 16 input channels (width 8: the tests' networks) the residual blocks' strided 1x1
  projection is the stride-1 1x1 convolution of every stride-th pixel (``Strided1x1``): the same
  function and parameters, and it avoids oneDNN's strided 1x1 backward on channels-last inputs with
  fewer than 16 input channels, which writes past its workspace on AVX-512 CPUs (oneDNN issue 6035: a
  segmentation fault, seen on an AMD EPYC here). From 16 channels on (every scale's network) the plain
  strided convolution stays: its kernels round differently, and the learning test's 48-frame training
  is chaotic enough that a different rounding moved its Car AP from above the floor (0.78) to 0.74.
* Convolutions of the Base and the ResNet stages use torchvision's ResNet initialisation (Kaiming
  normal, fan out): each is followed by a BatchNorm, so its scale does not matter.
* The top-down 1x1 convolutions are variance-preserving (Kaiming normal, fan in, gain 1: torchvision's
  FPN), as nothing normalises them. Kaiming fan-out with the ReLU gain (ragno before the learning study,
  ``net.init=legacy``) multiplied the variance by 6 at each of the three (fan in 3x fan out):
  out4 started at std ~12, its heads' inputs and gradients with it (docs/results/learning.md).
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ragno.errors import ConfigError
from ragno.models.merge import Merge, MergeFn


class Strided1x1(nn.Conv2d):
    """A 1x1 convolution of stride ``step`` (no padding) as a stride-1 one on ``x[..., ::step, ::step]``:
    the same output and parameters as ``nn.Conv2d(c_in, c_out, 1, step)`` (module docstring)."""

    def __init__(self, c_in: int, c_out: int, step: int, bias: bool = False) -> None:
        super().__init__(c_in, c_out, 1, 1, bias=bias)
        self.step = int(step)

    def forward(self, x: Tensor) -> Tensor:
        return super().forward(x[:, :, :: self.step, :: self.step] if self.step > 1 else x)


class BasicBlock(nn.Module):
    """ResNet18's residual block: two 3x3 convolutions with BatchNorm; a 1x1 projection when shape changes.

    Attribute names follow torchvision (``conv1, bn1, conv2, bn2, downsample``) so that its
    ImageNet weights map one to one. Tensor[B, c_in, H, W] -> Tensor[B, c_out, ceil(H/stride), ceil(W/stride)].
    """

    def __init__(self, c_in: int, c_out: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.relu = nn.ReLU(inplace=True)
        self.downsample: nn.Module | None = None
        if stride != 1 or c_in != c_out:
            # oneDNN's strided 1x1 backward fails below 16 input channels only (module docstring): the plain
            # convolution elsewhere, so that every scale's network (width >= 16) computes as it always did
            proj = Strided1x1(c_in, c_out, stride) if stride > 1 and c_in < 16 else nn.Conv2d(c_in, c_out, 1, stride, bias=False)
            self.downsample = nn.Sequential(proj, nn.BatchNorm2d(c_out))

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


def _stage(c_in: int, c_out: int, stride: int) -> nn.Sequential:
    return nn.Sequential(BasicBlock(c_in, c_out, stride), BasicBlock(c_out, c_out, 1))


def up_to(x: Tensor, ref: Tensor, mode: str = "nearest") -> Tensor:
    """Resize ``x`` (Tensor[B, C, h, w]) to ``ref``'s spatial size; bilinear uses align_corners=False."""
    size = ref.shape[-2:]
    if x.shape[-2:] == size:
        return x
    if mode == "nearest":
        return F.interpolate(x, size=size, mode="nearest")
    return F.interpolate(x, size=size, mode=mode, align_corners=False)


class FPNCore(nn.Module):
    """Base + ResNet18 stages + top-down path: an image or BEV grid -> [out16, out8, out4].

    Args:
        c_in: input channels (3 for the image, the per-voxel feature width for the BEV grid).
        width: w, channels of Res1 (the paper: 64); Res2..Res4 have 2w, 4w, 8w.
        base_stride: the Base's reduction: 4 (the paper: 7x7 stride-2 conv + 3x3 stride-2 max-pool),
            2 (the 7x7 conv at stride 2, no max-pool) or 1 (the 7x7 conv at stride 1, no max-pool).
            All maps are then at base_stride / 4 of the strides named here (out4 at base_stride).

    Attributes:
        out_channels: channels of (out16, out8, out4) = (4w, 2w, w).
    """

    def __init__(self, c_in: int, width: int = 64, base_stride: int = 4) -> None:
        super().__init__()
        if c_in < 1 or width < 1:
            raise ConfigError(f"FPNCore needs c_in >= 1 and width >= 1, got {c_in}, {width}")
        if base_stride not in (1, 2, 4):
            raise ConfigError(f"FPNCore base_stride must be 1, 2 or 4, got {base_stride}")
        w = width
        self.c_in, self.width, self.base_stride = c_in, w, base_stride
        conv = nn.Conv2d(c_in, w, 7, 1 if base_stride == 1 else 2, 3, bias=False)
        pool = [nn.MaxPool2d(3, 2, 1)] if base_stride == 4 else []
        self.base = nn.Sequential(conv, nn.BatchNorm2d(w), nn.ReLU(inplace=True), *pool)
        self.res1 = _stage(w, w, 1)
        self.res2 = _stage(w, 2 * w, 2)
        self.res3 = _stage(2 * w, 4 * w, 2)
        self.res4 = _stage(4 * w, 8 * w, 2)
        self.lateral16 = nn.Conv2d(12 * w, 4 * w, 1)
        self.lateral8 = nn.Conv2d(6 * w, 2 * w, 1)
        self.lateral4 = nn.Conv2d(3 * w, w, 1)
        self.out_channels: tuple[int, int, int] = (4 * w, 2 * w, w)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        self.init_laterals("variance")

    def laterals(self) -> tuple[nn.Conv2d, nn.Conv2d, nn.Conv2d]:
        return self.lateral16, self.lateral8, self.lateral4

    def init_laterals(self, scheme: str = "variance") -> None:
        """(Re-)initialise the top-down 1x1 convolutions: "variance" (Kaiming fan in, gain 1: the
        output keeps its input's scale) or "legacy" (Kaiming fan out, ReLU gain: x6 variance each)."""
        for m in self.laterals():
            if scheme == "variance":
                nn.init.kaiming_normal_(m.weight, mode="fan_in", nonlinearity="linear")
            elif scheme == "legacy":
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            else:
                raise ValueError(f"FPNCore.init_laterals: scheme must be 'variance' or 'legacy', got {scheme!r}")
            nn.init.zeros_(m.bias)

    def stages(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Res1..Res4 of ``x`` (Tensor[B, c_in, H, W]): w, 2w, 4w, 8w channels at 1/4, 1/8, 1/16, 1/32."""
        return self.stages_after_conv(self.base[0](x))

    def stages_after_conv(self, y: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """``stages`` from the Base convolution's output ``y`` on (its BatchNorm, ReLU, max-pool, Res1..Res4):
        for a caller that computes that convolution itself (the BEV branch, from the voxels)."""
        for layer in list(self.base)[1:]:
            y = layer(y)
        r1 = self.res1(y)
        r2 = self.res2(r1)
        r3 = self.res3(r2)
        r4 = self.res4(r3)
        return r1, r2, r3, r4

    def forward(self, x: Tensor, after_base_conv: bool = False) -> list[Tensor]:
        """Tensor[B, c_in, H, W] -> [out16 (Tensor[B, 4w, ~H/16, ~W/16]), out8 (2w, ~1/8), out4 (w, ~1/4)].

        Sizes are exactly H/16, H/8, H/4 when H and W are divisible by 32 (otherwise rounded up).
        ``after_base_conv``: ``x`` is already the Base convolution's output (``stages_after_conv``).
        """
        return self.top_down(*(self.stages_after_conv(x) if after_base_conv else self.stages(x)))

    def top_down(self, r1: Tensor, r2: Tensor, r3: Tensor, r4: Tensor) -> list[Tensor]:
        """The top-down path over Res1..Res4: [out16, out8, out4]."""
        out16 = self.lateral16(torch.cat([up_to(r4, r3), r3], dim=1))
        out8 = self.lateral8(torch.cat([up_to(out16, r2), r2], dim=1))
        out4 = self.lateral4(torch.cat([up_to(out8, r1), r1], dim=1))
        return [out16, out8, out4]


class FPNHead(nn.Module):
    """Per-scale Conv3x3 -> ReLU -> Conv1x1, resized to the finest scale and merged.

    Args:
        in_channels: channels of the pyramid maps, coarse to fine (out16, out8, out4): (4w, 2w, w).
        out_channels: c_task.
        hidden: channels of the 3x3 convolutions (the paper: 64).
        merge: merge op name ("max", "softmax") or a callable (``merge.py``).
        prior_bias: when given, the final 1x1 convolutions start with weights N(0, 0.01) and this bias,
            so that the merged output starts near it (the classification head's low prior).

    Shapes: [Tensor[B, c_s, h_s, w_s]] -> Tensor[B, out_channels, H4, W4], H4 x W4 the last map's size.
    """

    def __init__(
        self,
        in_channels: Sequence[int],
        out_channels: int,
        hidden: int = 64,
        merge: str | MergeFn = "softmax",
        prior_bias: float | None = None,
    ) -> None:
        super().__init__()
        if not in_channels or out_channels < 1 or hidden < 1:
            raise ConfigError(f"FPNHead needs scales, out_channels >= 1 and hidden >= 1, got {in_channels}, {out_channels}, {hidden}")
        self.branches = nn.ModuleList(
            nn.Sequential(nn.Conv2d(c, hidden, 3, 1, 1), nn.ReLU(inplace=True), nn.Conv2d(hidden, out_channels, 1)) for c in in_channels
        )
        self.merge = merge if isinstance(merge, Merge) else Merge(merge)
        self.in_channels = tuple(in_channels)
        self.out_channels = out_channels
        if prior_bias is not None:
            for branch in self.branches:
                nn.init.normal_(branch[-1].weight, std=0.01)
                nn.init.constant_(branch[-1].bias, prior_bias)

    def scales(self, pyramid: Sequence[Tensor]) -> list[Tensor]:
        """Each scale's output before the merge, resized to the finest map: S x Tensor[B, out_channels, H4, W4]."""
        if len(pyramid) != len(self.branches):
            raise ValueError(f"FPNHead expects {len(self.branches)} maps, got {len(pyramid)}")
        ref = pyramid[-1]
        return [up_to(branch(x), ref, mode="bilinear") for branch, x in zip(self.branches, pyramid)]

    def forward(self, pyramid: Sequence[Tensor]) -> Tensor:
        return self.merge(self.scales(pyramid))

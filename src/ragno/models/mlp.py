"""Per-voxel linear layers: Linear -> BatchNorm1d -> ReLU, as in PointPillars' pillar feature net.

Decision: the BatchNorm's running statistics follow with momentum 0.1 (PyTorch's default, that of the
FPN cores' BatchNorm2d), not PointPillars' 0.01. With 0.01 at the CPU scale's ~50 steps per epoch the
running statistics were still 60 % their initial (0, 1) after the first epoch, so every evaluation
in eval mode (validation, ``ragno eval`` of a short run) measured that lag: a network fitted to one
batch to a loss of 0.03 in training mode scored 7.5 in eval mode after 80 steps (tests/test_module.py).
Training itself uses batch statistics and is the same either way.
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

#: Running-statistics momentum of the per-voxel BatchNorms (module docstring).
VOXEL_BN_MOMENTUM = 0.1


class VoxelBatchNorm(nn.BatchNorm1d):
    """``BatchNorm1d`` over voxels that also accepts a single voxel in training.

    Batch statistics of one row are undefined (PyTorch raises); such a batch is normalised with the
    running statistics instead, and the running statistics are left unchanged.
    """

    def forward(self, x: Tensor) -> Tensor:
        if self.training and x.shape[0] < 2:
            return F.batch_norm(x, self.running_mean, self.running_var, self.weight, self.bias, False, 0.0, self.eps)
        return super().forward(x)


class VoxelMLP(nn.Sequential):
    """``layers`` x (Linear without bias -> VoxelBatchNorm -> ReLU) on per-voxel features.

    Args:
        in_channels: input features per voxel.
        out_channels: output features per voxel (every layer has this width).
        layers: number of Linear layers (>= 1).

    Shapes: Tensor[V, in_channels] -> Tensor[V, out_channels] (non-negative: the last ReLU keeps
    the scattered BEV map's empty cells, which are 0, the smallest value).
    """

    def __init__(self, in_channels: int, out_channels: int, layers: int = 2) -> None:
        if in_channels < 1 or out_channels < 1 or layers < 1:
            raise ValueError(f"VoxelMLP needs in_channels, out_channels, layers >= 1, got {in_channels}, {out_channels}, {layers}")
        mods: list[nn.Module] = []
        c = in_channels
        for _ in range(layers):
            bn = VoxelBatchNorm(out_channels, eps=1e-3, momentum=VOXEL_BN_MOMENTUM)
            mods += [nn.Linear(c, out_channels, bias=False), bn, nn.ReLU(inplace=True)]
            c = out_channels
        super().__init__(*mods)
        self.in_channels = in_channels
        self.out_channels = out_channels

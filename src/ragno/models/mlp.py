"""Per-voxel linear layers: Linear -> BatchNorm1d -> ReLU, as in PointPillars' pillar feature net."""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn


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
            mods += [nn.Linear(c, out_channels, bias=False), VoxelBatchNorm(out_channels, eps=1e-3, momentum=0.01), nn.ReLU(inplace=True)]
            c = out_channels
        super().__init__(*mods)
        self.in_channels = in_channels
        self.out_channels = out_channels

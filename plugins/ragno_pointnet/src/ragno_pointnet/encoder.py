"""``PointNetEncoder``: a small PointNet over each voxel's raw points (ragno's encoder contract).

    grouped points [V, K, 4] --per-point inputs [N, 9]--> shared MLP [N, hidden]
        --max over each voxel's valid points--> [V, hidden] --Linear--> [V, width]

Per-point inputs (9, dimensionless, of order 1; decision, as ragno's NDT encoder normalises):

=========================  ===================================================================
inputs                     value
=========================  ===================================================================
x, y, z - voxel mean (3)   offset from the mean of the voxel's kept points, / (cell, cell, z_scale)
x, y - cell centre (2)     position inside the voxel's column, / cell: in [-0.5, 0.5]
z (1)                      (z - z_offset) / z_scale
intensity (1)              as read (KITTI: [0, 1])
cell position (2)          cell centre mapped to [-1, 1] over the grid's x and y ranges (range)
=========================  ===================================================================

Only the valid points (``grouped_mask``) pass the shared MLP, so padding never reaches the
batch-norm statistics or the max.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ragno.data.grid import BEVGrid
from ragno.errors import ConfigError
from ragno.models.encoders import grouped_points
from ragno.models.mlp import VoxelMLP
from ragno.structures import Batch

NUM_POINT_INPUTS = 9


def point_inputs(points: Tensor, mask: Tensor, coords: Tensor, grid: BEVGrid, z_offset: float = -1.0, z_scale: float = 1.0) -> Tensor:
    """The normalised per-point inputs of the module docstring's table.

    Args:
        points (Tensor[V, K, 4]): x, y, z (m), intensity of up to K points per voxel, zero padded.
        mask (Tensor[V, K], bool): True for a real point.
        coords (Tensor[V, 3], long): (sample, ix, iy) on ``grid``'s input cells.
        grid: the BEV grid; z_offset, z_scale: height normalisation (m).

    Returns:
        Tensor[V, K, 9], float32 (rows of padded points are meaningless; select with ``mask``).
    """
    p = points.to(torch.float32)
    m = mask.to(torch.float32)[..., None]  # [V, K, 1]
    count = m.sum(dim=1).clamp(min=1)  # [V, 1]
    mean = (p[..., :3] * m).sum(dim=1) / count  # [V, 3]
    xc, yc = grid.cell_center(coords[:, 1], coords[:, 2])  # [V] each, m
    c, zs = float(grid.cell), float(z_scale)
    rel_mean = (p[..., :3] - mean[:, None, :]) / p.new_tensor([c, c, zs])
    rel_cell = (p[..., :2] - torch.stack([xc, yc], dim=1)[:, None, :]) / c
    z = (p[..., 2:3] - float(z_offset)) / zs
    (x0, x1), (y0, y1) = grid.x_range, grid.y_range
    pos = torch.stack([(xc - x0) / (x1 - x0) * 2 - 1, (yc - y0) / (y1 - y0) * 2 - 1], dim=1)  # [V, 2]
    pos = pos[:, None, :].expand(-1, p.shape[1], -1)
    return torch.cat([rel_mean, rel_cell, z, p[..., 3:4], pos], dim=2)


class PointNetEncoder(nn.Module):
    """Shared MLP per point -> max over the voxel's points -> Linear -> ``width`` features per voxel.

    Args:
        grid: the BEV grid the voxels live on.
        width: output features per voxel (``out_channels``).
        hidden: channels of the shared per-point MLP.
        layers: Linear -> BatchNorm -> ReLU layers of the shared MLP (>= 1).
        z_offset, z_scale: height normalisation (m).

    ``needs_grouped_points = True`` tells a builder that the config must set ``voxel.max_group``.
    """

    needs_grouped_points = True

    def __init__(self, grid: BEVGrid | None = None, width: int = 64, hidden: int = 64, layers: int = 2,
                 z_offset: float = -1.0, z_scale: float = 1.0) -> None:
        super().__init__()
        if z_scale <= 0:
            raise ConfigError(f"encoder=pointnet option z_scale must be > 0, got {z_scale}")
        self.grid = grid if grid is not None else BEVGrid()
        self.z_offset, self.z_scale = float(z_offset), float(z_scale)
        self.shared = VoxelMLP(NUM_POINT_INPUTS, hidden, layers)
        self.out = nn.Linear(hidden, width)
        self.hidden = hidden
        self.out_channels = width

    def forward(self, batch: Batch) -> Tensor:
        """``batch.grouped_points`` [V, K, 4], ``grouped_mask`` [V, K], ``voxel_coords`` [V, 3] -> Tensor[V, width].

        Raises:
            ConfigError: the batch has no grouped points (``voxel.max_group`` not set).
            DataError: they do not match the voxels.
        """
        pts, mask = grouped_points(batch, "pointnet")
        x = point_inputs(pts, mask, batch.voxel_coords, self.grid, self.z_offset, self.z_scale)  # [V, K, 9]
        mask = mask.to(torch.bool)
        feats = self.shared(x[mask])  # [N valid, hidden], >= 0 (last ReLU)
        # Max over each voxel's valid points: padded slots hold 0, which never exceeds a ReLU output,
        # and a voxel without kept points (not produced by the voxelizer) gets 0.
        dense = feats.new_zeros(pts.shape[0], pts.shape[1], self.hidden)
        dense[mask] = feats
        return self.out(dense.amax(dim=1))

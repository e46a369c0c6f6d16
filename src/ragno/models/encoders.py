"""Per-voxel LiDAR encoders: ``Batch`` -> Tensor[V, out_channels] (PAPER.md "Per-voxel LiDAR features").

Contract (also for plugins): an encoder is an ``nn.Module`` with an ``out_channels`` attribute
whose ``forward(batch: Batch)`` returns one feature row per voxel of ``batch.voxel_features``, in
the same order.

``NDTEncoder`` normalises the 15 NDT features before its linear layers (decision), so that every
input is dimensionless and of order 1 wherever the voxel is:

| inputs (18) | value |
|---|---|
| mean x, y; min x, y; max x, y (6) | (value - cell centre) / cell: the position inside the voxel's own column, in [-0.5, 0.5] (absolute metres would be ~800 cells' worth of scale) |
| mean z, min z, max z (3) | (z - z_offset) / z_scale (defaults -1 m and 1 m: about the middle and the height of cars for a roof LiDAR ~1.7 m above the road) |
| covariance (6) | cov_ij / (s_i s_j) with s = (cell, cell, z_scale): the xy block is bounded by 1/4 and, by Cauchy-Schwarz, the cross terms by the z spread |
| log count (1) | log(num_points): the density, which falls with range and layers kept |
| cell position (2) | cell centre mapped to [-1, 1] over the grid's x and y ranges: where the voxel is (range), which the relative means above no longer say |

``subcell=True`` (an option, off by default) adds 2 inputs: the voxel's mean x, y relative to the
centre of the *output* cell it falls in, over the output cell's side (in [-0.5, 0.5]): where inside
the output cell the points lie, which is what the (dx, dy) regression asks for and what the
stride-4 Base (a strided 7x7 convolution and a max-pool) otherwise has to infer from the input
cells' phase.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ragno.data.grid import BEVGrid
from ragno.errors import ConfigError, DataError
from ragno.models.mlp import VoxelMLP
from ragno.structures import Batch

NUM_NDT = 15
NUM_NDT_INPUTS = 18


def ndt_inputs(features: Tensor, num_points: Tensor, coords: Tensor, grid: BEVGrid, z_offset: float = -1.0, z_scale: float = 1.0) -> Tensor:
    """The normalised NDT inputs of the module docstring's table.

    Args:
        features (Tensor[V, 15]): mean x, y, z; covariance xx, xy, xz, yy, yz, zz; min x, y, z; max x, y, z (m, m^2).
        num_points (Tensor[V]): points per voxel (>= 1).
        coords (Tensor[V, 3], long): (sample, ix, iy) on ``grid``'s input cells.
        grid: the BEV grid; z_offset, z_scale: height normalisation (m).

    Returns:
        Tensor[V, 18], float32: mean x, y, z | cov xx, xy, xz, yy, yz, zz | min x, y, z | max x, y, z |
        log count | cell x, y.
    """
    if features.ndim != 2 or features.shape[1] != NUM_NDT:
        raise DataError(f"NDTEncoder: voxel_features must be [V, {NUM_NDT}], got {tuple(features.shape)}")
    f = features.to(torch.float32)
    xc, yc = grid.cell_center(coords[:, 1], coords[:, 2])
    c, zs = grid.cell, float(z_scale)
    centre = torch.stack([xc, yc, torch.full_like(xc, float(z_offset))], dim=1)  # [V, 3]
    scale = f.new_tensor([c, c, zs])
    mean = (f[:, 0:3] - centre) / scale
    lo = (f[:, 9:12] - centre) / scale
    hi = (f[:, 12:15] - centre) / scale
    # xx, xy, xz, yy, yz, zz divided by s_i * s_j
    cov = f[:, 3:9] / f.new_tensor([c * c, c * c, c * zs, c * c, c * zs, zs * zs])
    log_n = torch.log(num_points.to(torch.float32).clamp(min=1))[:, None]
    (x0, x1), (y0, y1) = grid.x_range, grid.y_range
    pos = torch.stack([(xc - x0) / (x1 - x0) * 2 - 1, (yc - y0) / (y1 - y0) * 2 - 1], dim=1)
    return torch.cat([mean, cov, lo, hi, log_n, pos], dim=1)


class NDTEncoder(nn.Module):
    """NDT features, normalised (``ndt_inputs``) -> ``layers`` x (Linear -> BatchNorm -> ReLU) -> width.

    Args:
        grid: the BEV grid the voxels live on.
        width: output features per voxel (the paper: 64).
        layers: number of linear layers.
        z_offset, z_scale: height normalisation (m).
    """

    def __init__(
        self,
        grid: BEVGrid | None = None,
        width: int = 64,
        layers: int = 2,
        z_offset: float = -1.0,
        z_scale: float = 1.0,
        subcell: bool = False,
    ) -> None:
        super().__init__()
        if z_scale <= 0:
            raise ConfigError(f"encoder option z_scale must be > 0, got {z_scale}")
        self.grid = grid if grid is not None else BEVGrid()
        self.z_offset, self.z_scale = float(z_offset), float(z_scale)
        self.subcell = bool(subcell)
        self.mlp = VoxelMLP(NUM_NDT_INPUTS + 2 * self.subcell, width, layers)
        self.out_channels = width

    def forward(self, batch: Batch) -> Tensor:
        """``batch.voxel_features`` [V, 15], ``voxel_num_points`` [V], ``voxel_coords`` [V, 3] -> Tensor[V, width]."""
        x = ndt_inputs(batch.voxel_features, batch.voxel_num_points, batch.voxel_coords, self.grid, self.z_offset, self.z_scale)
        if self.subcell:
            x = torch.cat([x, subcell_inputs(batch.voxel_features, self.grid)], dim=1)
        return self.mlp(x)


def subcell_inputs(features: Tensor, grid: BEVGrid) -> Tensor:
    """The voxels' mean x, y relative to the centre of their output cell, over its side: Tensor[V, 2] in [-0.5, 0.5]."""
    xy = features[:, 0:2].to(torch.float32)
    ox, oy = grid.cell_index(xy, out=True)
    nxo, nyo = grid.out_shape
    cx, cy = grid.cell_center(ox.clamp(0, nxo - 1), oy.clamp(0, nyo - 1), out=True)
    return torch.stack([xy[:, 0] - cx, xy[:, 1] - cy], dim=1) / grid.out_cell


class NoEncoder(nn.Module):
    """No LiDAR features (the Cam configuration): Tensor[V, 0]."""

    out_channels = 0

    def forward(self, batch: Batch) -> Tensor:
        return batch.voxel_features.new_zeros(batch.voxel_features.shape[0], 0)


def grouped_points(batch: Batch, encoder: str) -> tuple[Tensor, Tensor]:
    """The batch's raw points per voxel, checked: (Tensor[V, K, 4], Tensor[V, K] bool mask).

    For point-based encoders (PFN, plugins); ``encoder`` names the choice in messages.

    Raises:
        ConfigError: the batch has none (``voxel.max_group`` not set).
        DataError: their shapes do not match the voxels.
    """
    pts, mask = batch.grouped_points, batch.grouped_mask
    if pts is None or mask is None:
        raise ConfigError(
            f"encoder={encoder} needs each voxel's raw points, but the batch has none: "
            "set voxel.max_group (e.g. voxel.max_group=32) so that the voxelizer keeps them"
        )
    v = batch.voxel_coords.shape[0]
    if pts.ndim != 3 or pts.shape[0] != v or pts.shape[2] != 4 or mask.shape != pts.shape[:2]:
        raise DataError(
            f"encoder={encoder}: grouped_points must be [V={v}, K, 4] with grouped_mask [V, K], "
            f"got {tuple(pts.shape)} and {tuple(mask.shape)}"
        )
    return pts, mask


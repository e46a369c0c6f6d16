"""Fusion: per-voxel image and LiDAR features -> the BEV feature pyramid [out16, out8, out4].

Contract (also for plugins): a fusion is an ``nn.Module`` with attributes ``uses_image``,
``uses_lidar`` (bool), ``image_channels``, ``lidar_channels`` (the per-voxel widths it expects, 0 when
unused) and ``out_channels`` (the pyramid's channels, coarse to fine); ``forward(image_features,
lidar_features, coords, batch_size)`` takes Tensor[V, image_channels] | None, Tensor[V, lidar_channels]
| None, the voxel coords Tensor[V, 3] (b, ix, iy) and B, and returns the pyramid, a list of
Tensor[B, c_s, ~NX/s, ~NY/s] for s = 16, 8, 4.

* ``ConcatFusion`` (Cam3D): [image | LiDAR] per voxel -> linear layers -> width -> BEV grid -> BEV FPN core.
* ``NoFusion`` (Cam: modality "image"; 3D: modality "lidar"): one modality -> linear layers -> ... the same.
* ``LateFusion``: each modality through its own linear layers, BEV grid and BEV FPN core; the two
  pyramids are merged per scale by concatenation + Conv1x1(2c -> c) (decision: a learned merge, so
  that either modality can dominate where it is more reliable).
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor, nn

from ragno.data.grid import BEVGrid
from ragno.errors import ConfigError, DataError
from ragno.models.fpn import FPNCore
from ragno.models.mlp import VoxelMLP
from ragno.models.scatter import scatter_to_bev
from ragno.models.sparse_conv import sparse_conv2d


class BEVBranch(nn.Module):
    """Per-voxel linear layers -> scatter to the BEV grid -> BEV FPN core (Base Conv2D(w, w, 7, 2, 3)).

    The scatter and the Base convolution are one sparse step (``sparse_conv2d``) where the Base runs at
    stride 2; ``bev`` still makes the dense input map (pictures, diagnostics).

    Args:
        in_channels: per-voxel input features.
        grid: the BEV grid (NX x NY input cells).
        width: w, per-voxel features scattered and the BEV core's width.
        layers: linear layers before the scatter; 0 passes the input through (needs in_channels == width).
        base_stride: the BEV core's Base reduction (``FPNCore``: 4, the paper's; 2 or 1 keep more of the
            sparse grid); the finest map is then at base_stride input cells, which must be the grid's out_stride.
    """

    def __init__(self, in_channels: int, grid: BEVGrid, width: int = 64, layers: int = 2, base_stride: int = 4) -> None:
        super().__init__()
        if layers == 0 and in_channels != width:
            raise ConfigError(f"fusion option layers=0 needs per-voxel features of width {width}, got {in_channels}")
        if grid.out_stride != base_stride:
            raise ConfigError(
                f"voxel.out_stride={grid.out_stride} must equal net.base_stride={base_stride}: the BEV pyramid's finest map is "
                "at the Base's stride (the paper: 4; the same output cells at base_stride 2: voxel.out_stride=2, voxel.cell x 2)"
            )
        self.mlp: nn.Module = VoxelMLP(in_channels, width, layers) if layers > 0 else nn.Identity()
        self.core = FPNCore(width, width, base_stride)
        self.nx, self.ny = grid.nx, grid.ny
        self.out_channels = self.core.out_channels

    def bev(self, features: Tensor, coords: Tensor, batch_size: int) -> Tensor:
        """Tensor[V, in_channels] -> BEV input map Tensor[B, width, NX, NY]."""
        return scatter_to_bev(self.mlp(features), coords, batch_size, self.nx, self.ny)

    def forward(self, features: Tensor, coords: Tensor, batch_size: int) -> list[Tensor]:
        """The core's pyramid of ``bev(...)``; at a Base stride of 2 or 4 (7x7 convolution at stride 2) that
        convolution is read straight from the voxels (``sparse_conv2d``: the same values, no dense input grid)."""
        conv = self.core.base[0]
        if conv.stride != (2, 2):
            return self.core(self.bev(features, coords, batch_size))
        y = sparse_conv2d(self.mlp(features), coords, batch_size, self.nx, self.ny, conv.weight, 2, int(conv.padding[0]))
        return self.core(y, after_base_conv=True)


def _need(name: str, t: Tensor | None, channels: int) -> Tensor:
    if t is None or t.ndim != 2 or t.shape[1] != channels:
        got = None if t is None else tuple(t.shape)
        raise DataError(f"fusion: {name} features must be [V, {channels}], got {got}")
    return t


def _check_both(name: str, image_channels: int, lidar_channels: int) -> None:
    if image_channels < 1 or lidar_channels < 1:
        raise ConfigError(f"fusion={name} needs image and LiDAR features, got widths {image_channels} and {lidar_channels}")


class ConcatFusion(nn.Module):
    """Cam3D: concat(image features, LiDAR features) per voxel -> ``BEVBranch``.

    Args:
        image_channels: per-voxel image features (the backbone's out_channels).
        lidar_channels: per-voxel LiDAR features (the encoder's out_channels).
        grid: the BEV grid; width: w; layers: linear layers after the concatenation.
        base_stride: the BEV core's Base reduction (``BEVBranch``).
    """

    uses_image = True
    uses_lidar = True

    def __init__(
        self, image_channels: int = 64, lidar_channels: int = 64, grid: BEVGrid | None = None, width: int = 64, layers: int = 2,
        base_stride: int = 4,
    ) -> None:
        super().__init__()
        _check_both("concat", image_channels, lidar_channels)
        self.image_channels, self.lidar_channels = image_channels, lidar_channels
        self.branch = BEVBranch(image_channels + lidar_channels, grid or BEVGrid(), width, layers, base_stride)
        self.out_channels = self.branch.out_channels

    def forward(self, image_features: Tensor | None, lidar_features: Tensor | None, coords: Tensor, batch_size: int) -> list[Tensor]:
        x = torch.cat([_need("image", image_features, self.image_channels), _need("lidar", lidar_features, self.lidar_channels)], dim=1)
        return self.branch(x, coords, batch_size)


class NoFusion(nn.Module):
    """A single modality reaches the BEV grid: "image" (Cam) or "lidar" (3D) -> ``BEVBranch``.

    Args:
        modality: "image" or "lidar".
        in_channels: per-voxel features of that modality; ``None`` takes ``image_channels`` or
            ``lidar_channels`` by modality (the constructor contract every fusion shares).
        grid: the BEV grid; width: w; layers: linear layers before the scatter (0: none).
        base_stride: the BEV core's Base reduction (``BEVBranch``).
    """

    def __init__(
        self,
        modality: Literal["image", "lidar"] = "image",
        in_channels: int | None = None,
        grid: BEVGrid | None = None,
        width: int = 64,
        layers: int = 2,
        image_channels: int = 64,
        lidar_channels: int = 64,
        base_stride: int = 4,
    ) -> None:
        super().__init__()
        if modality not in ("image", "lidar"):
            raise ConfigError(f"fusion=none option modality must be 'image' or 'lidar', got {modality!r}")
        if in_channels is None:
            in_channels = image_channels if modality == "image" else lidar_channels
        if in_channels < 1:
            raise ConfigError(f"fusion=none modality={modality} needs features of width >= 1, got {in_channels}")
        self.modality = modality
        self.uses_image, self.uses_lidar = modality == "image", modality == "lidar"
        self.image_channels = in_channels if self.uses_image else 0
        self.lidar_channels = in_channels if self.uses_lidar else 0
        self.branch = BEVBranch(in_channels, grid or BEVGrid(), width, layers, base_stride)
        self.out_channels = self.branch.out_channels

    def forward(self, image_features: Tensor | None, lidar_features: Tensor | None, coords: Tensor, batch_size: int) -> list[Tensor]:
        if self.uses_image:
            x = _need("image", image_features, self.image_channels)
        else:
            x = _need("lidar", lidar_features, self.lidar_channels)
        return self.branch(x, coords, batch_size)


class LateFusion(nn.Module):
    """Image and LiDAR each through its own ``BEVBranch``; pyramids merged per scale (concat + Conv1x1).

    Args:
        image_channels, lidar_channels: per-voxel widths of the two modalities.
        grid: the BEV grid; width: w; layers: linear layers of each branch.
        base_stride: the BEV cores' Base reduction (``BEVBranch``).
    """

    uses_image = True
    uses_lidar = True

    def __init__(
        self, image_channels: int = 64, lidar_channels: int = 64, grid: BEVGrid | None = None, width: int = 64, layers: int = 2,
        base_stride: int = 4,
    ) -> None:
        super().__init__()
        _check_both("late", image_channels, lidar_channels)
        grid = grid or BEVGrid()
        self.image_channels, self.lidar_channels = image_channels, lidar_channels
        self.image_branch = BEVBranch(image_channels, grid, width, layers, base_stride)
        self.lidar_branch = BEVBranch(lidar_channels, grid, width, layers, base_stride)
        self.out_channels = self.image_branch.out_channels
        self.merge = nn.ModuleList(nn.Conv2d(2 * c, c, 1) for c in self.out_channels)

    def forward(self, image_features: Tensor | None, lidar_features: Tensor | None, coords: Tensor, batch_size: int) -> list[Tensor]:
        img = self.image_branch(_need("image", image_features, self.image_channels), coords, batch_size)
        lid = self.lidar_branch(_need("lidar", lidar_features, self.lidar_channels), coords, batch_size)
        return [conv(torch.cat([a, b], dim=1)) for conv, a, b in zip(self.merge, img, lid)]

"""Fusion modules: per-voxel features -> BEV pyramid."""

from __future__ import annotations

import pytest
import torch

from ragno.data.grid import BEVGrid
from ragno.errors import ConfigError, DataError
from ragno.models.fusion import BEVBranch, ConcatFusion, LateFusion, NoFusion

GRID = BEVGrid(x_range=(0, 16), y_range=(-8, 8), cell=0.25)  # 64 x 64 cells, output 16 x 16


def _voxels(v: int = 30, b: int = 2) -> torch.Tensor:
    cells = torch.randperm(64 * 64)[:v]
    return torch.stack([torch.arange(v) % b, cells // 64, cells % 64], dim=1)


def _shapes(pyramid: list[torch.Tensor]) -> list[tuple[int, ...]]:
    return [tuple(p.shape) for p in pyramid]


EXPECTED = [(2, 64, 4, 4), (2, 32, 8, 8), (2, 16, 16, 16)]


def test_concat() -> None:
    fus = ConcatFusion(16, 8, GRID, width=16)
    assert fus.branch.mlp[0].in_features == 24 and fus.uses_image and fus.uses_lidar
    assert _shapes(fus(torch.rand(30, 16), torch.rand(30, 8), _voxels(), 2)) == EXPECTED
    assert fus.out_channels == (64, 32, 16)
    with pytest.raises(DataError, match=r"lidar features must be \[V, 8\]"):
        fus(torch.rand(30, 16), None, _voxels(), 2)
    with pytest.raises(ConfigError, match="fusion=concat needs image and LiDAR"):
        ConcatFusion(16, 0, GRID)


def test_none_image_and_lidar() -> None:
    img = NoFusion("image", 16, GRID, width=16)
    assert (img.uses_image, img.uses_lidar, img.image_channels, img.lidar_channels) == (True, False, 16, 0)
    assert _shapes(img(torch.rand(30, 16), None, _voxels(), 2)) == EXPECTED
    lid = NoFusion("lidar", 16, GRID, width=16, layers=0)
    assert isinstance(lid.branch.mlp, torch.nn.Identity)
    assert _shapes(lid(None, torch.rand(30, 16), _voxels(), 2)) == EXPECTED
    with pytest.raises(ConfigError, match="modality must be 'image' or 'lidar'"):
        NoFusion("radar", 16, GRID)
    with pytest.raises(ConfigError, match="layers=0 needs per-voxel features of width 16"):
        NoFusion("lidar", 15, GRID, width=16, layers=0)


def test_late() -> None:
    fus = LateFusion(16, 8, GRID, width=16)
    assert fus.image_branch.core is not fus.lidar_branch.core
    assert [m.in_channels for m in fus.merge] == [128, 64, 32]
    assert _shapes(fus(torch.rand(30, 16), torch.rand(30, 8), _voxels(), 2)) == EXPECTED
    with pytest.raises(ConfigError, match="fusion=late needs image and LiDAR"):
        LateFusion(0, 8, GRID)


def test_branch_scatters_mlp_output() -> None:
    branch = BEVBranch(4, GRID, width=8).eval()
    coords = torch.tensor([[0, 3, 5], [1, 63, 0]])
    feats = torch.rand(2, 4)
    bev = branch.bev(feats, coords, 2)
    assert bev.shape == (2, 8, 64, 64)
    torch.testing.assert_close(bev[0, :, 3, 5], branch.mlp(feats)[0])
    torch.testing.assert_close(bev[1, :, 63, 0], branch.mlp(feats)[1])
    torch.testing.assert_close(bev.abs().sum(), branch.mlp(feats).abs().sum())


def test_grid_not_divisible_by_32() -> None:
    grid = BEVGrid(x_range=(0, 12), y_range=(-6, 6), cell=0.25)  # 48 x 48, output 12 x 12
    fus = NoFusion("lidar", 8, grid, width=8)
    coords = torch.tensor([[0, 0, 0], [0, 47, 47]])
    assert fus(None, torch.rand(2, 8), coords, 1)[-1].shape == (1, 8, 12, 12)


def test_base_stride_2_on_a_grid_of_output_stride_2_and_the_mismatch_error() -> None:
    grid = BEVGrid(x_range=(0.0, 16.0), y_range=(-8.0, 8.0), cell=0.25, out_stride=2)  # 64 x 64 cells
    branch = BEVBranch(5, grid, width=8, base_stride=2)
    coords = torch.tensor([[0, 3, 4], [0, 10, 60], [1, 63, 0]])
    out16, out8, out4 = branch(torch.randn(3, 5), coords, 2)
    assert out4.shape == (2, 8, *grid.out_shape)  # the finest map is the heads' output grid
    with pytest.raises(ConfigError, match=r"voxel.out_stride=2 must equal net.base_stride=4"):
        BEVBranch(5, grid, width=8)
    with pytest.raises(ConfigError, match=r"voxel.out_stride=2 must equal net.base_stride=4"):
        NoFusion("lidar", 5, grid, width=8)
    assert ConcatFusion(3, 4, grid, width=8, base_stride=2).branch.core.base_stride == 2

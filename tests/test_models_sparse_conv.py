"""The BEV core's Base convolution from the voxels equals the dense convolution of the scattered map."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from ragno.data.errors import DataError
from ragno.data.grid import BEVGrid
from ragno.models.fusion import BEVBranch
from ragno.models.scatter import scatter_to_bev
from ragno.models.sparse_conv import sparse_conv2d


def _voxels(batch: int, nx: int, ny: int, per_sample: int, c: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    coords = []
    for b in range(batch):
        cells = torch.randperm(nx * ny, generator=g)[:per_sample]
        coords.append(torch.stack([torch.full_like(cells, b), cells // ny, cells % ny], 1))
    coords = torch.cat(coords)
    # The map's four borders and corners are occupied: their taps reach beyond the map.
    corners = torch.tensor([[0, 0, 0], [0, nx - 1, ny - 1], [0, 0, ny - 1], [0, nx - 1, 0]])
    keep = ~(coords[:, None, :] == corners[None]).all(-1).any(1)
    coords = torch.cat([coords[keep], corners])
    return torch.randn(coords.shape[0], c, generator=g), coords


@pytest.mark.parametrize("batch,nx,ny,k,padding", [(1, 20, 16, 7, 3), (3, 15, 22, 7, 3), (2, 9, 9, 3, 1), (1, 8, 8, 5, 0)])
def test_values_and_gradients_are_the_dense_convolutions(batch, nx, ny, k, padding):
    feats, coords = _voxels(batch, nx, ny, per_sample=nx * ny // 4, c=5)
    weight = torch.randn(6, 5, k, k, generator=torch.Generator().manual_seed(1))
    f1, w1 = feats.clone().requires_grad_(), weight.clone().requires_grad_()
    f2, w2 = feats.clone().requires_grad_(), weight.clone().requires_grad_()
    sparse = sparse_conv2d(f1, coords, batch, nx, ny, w1, 2, padding)
    dense = F.conv2d(scatter_to_bev(f2, coords, batch, nx, ny), w2, None, 2, padding)
    assert sparse.shape == dense.shape and sparse.is_contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(sparse, dense, rtol=1e-5, atol=1e-5)
    grad = torch.randn_like(dense)
    (sparse * grad).sum().backward()
    (dense * grad).sum().backward()
    torch.testing.assert_close(f1.grad, f2.grad, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(w1.grad, w2.grad, rtol=1e-5, atol=1e-4)


def test_no_voxels_give_zeros_and_bad_shapes_are_refused():
    out = sparse_conv2d(torch.zeros(0, 4), torch.zeros(0, 3, dtype=torch.long), 2, 10, 10, torch.randn(3, 4, 7, 7), 2, 3)
    assert out.shape == (2, 3, 5, 5) and not out.any()
    with pytest.raises(DataError, match="sparse_conv2d"):
        sparse_conv2d(torch.zeros(4, 5), torch.zeros(4, 3, dtype=torch.long), 1, 10, 10, torch.randn(3, 4, 7, 7), 2, 3)


@pytest.mark.parametrize("base_stride", [4, 2, 1])
def test_the_bev_branch_is_its_core_on_the_dense_map(base_stride):
    grid = BEVGrid(x_range=(0.0, 8.0), y_range=(-4.0, 4.0), cell=0.25, out_stride=base_stride)  # 32 x 32 cells
    branch = BEVBranch(7, grid, width=8, layers=2, base_stride=base_stride).eval()
    feats, coords = _voxels(2, grid.nx, grid.ny, per_sample=150, c=7, seed=3)
    with torch.no_grad():
        got = branch(feats, coords, 2)
        want = branch.core(branch.bev(feats, coords, 2))
    assert len(got) == len(want) == 3
    for g, w in zip(got, want):
        torch.testing.assert_close(g, w, rtol=1e-4, atol=1e-4)

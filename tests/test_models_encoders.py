"""NDT feature normalisation and the per-voxel encoders."""

from __future__ import annotations

import math

import pytest
import torch

from ragno.data.grid import BEVGrid
from ragno.errors import ConfigError, DataError
from ragno.models.encoders import NDTEncoder, NoEncoder, ndt_inputs
from ragno.structures import Batch


def _batch(features: torch.Tensor, num_points: torch.Tensor, coords: torch.Tensor) -> Batch:
    v = features.shape[0]
    return Batch(
        images=torch.zeros(1, 3, 8, 8),
        image_sizes=torch.tensor([[8, 8]]),
        lidar_to_image=torch.zeros(1, 3, 4),
        voxel_features=features,
        voxel_num_points=num_points,
        voxel_coords=coords,
        main_pixels=torch.zeros(v, 2),
        boxes=[],
        dontcare=[],
        infos=[],
    )


def test_ndt_inputs_by_hand() -> None:
    grid = BEVGrid()  # 0.0625 m cells over x [0, 50), y [-25, 25)
    # cell (10, 400): centre x = 10.5 * 0.0625 = 0.65625, y = -25 + 400.5 * 0.0625 = 0.03125
    f = torch.tensor(
        [[0.66, 0.01, -0.5, 0.0004, 0.0001, 0.002, 0.0009, 0.003, 0.25, 0.64, 0.0, -1.2, 0.68, 0.05, 0.3]]
    )  # mean xyz | cov xx xy xz yy yz zz | min xyz | max xyz
    x = ndt_inputs(f, torch.tensor([4]), torch.tensor([[0, 10, 400]]), grid, z_offset=-1.0, z_scale=2.0)
    c = 0.0625
    expected = [
        (0.66 - 0.65625) / c, (0.01 - 0.03125) / c, (-0.5 + 1.0) / 2.0,
        0.0004 / c**2, 0.0001 / c**2, 0.002 / (c * 2.0), 0.0009 / c**2, 0.003 / (c * 2.0), 0.25 / 4.0,
        (0.64 - 0.65625) / c, (0.0 - 0.03125) / c, (-1.2 + 1.0) / 2.0,
        (0.68 - 0.65625) / c, (0.05 - 0.03125) / c, (0.3 + 1.0) / 2.0,
        math.log(4.0),
        0.65625 / 50 * 2 - 1, (0.03125 + 25) / 50 * 2 - 1,
    ]  # fmt: skip
    assert x.shape == (1, 18)
    torch.testing.assert_close(x[0], torch.tensor(expected), rtol=1e-5, atol=1e-5)


def test_encoder_shapes_single_voxel_and_empty() -> None:
    grid = BEVGrid(x_range=(0, 16), y_range=(-8, 8), cell=0.25)
    enc = NDTEncoder(grid, width=16).train()
    feats = torch.rand(5, 15)
    out = enc(_batch(feats, torch.randint(1, 9, (5,)), torch.tensor([[0, 1, 2], [0, 3, 4], [1, 5, 6], [1, 7, 8], [1, 9, 9]])))
    assert out.shape == (5, 16) and bool((out >= 0).all())
    assert enc(_batch(feats[:1], torch.tensor([3]), torch.tensor([[0, 1, 2]]))).shape == (1, 16)  # batch-norm on one voxel
    assert enc(_batch(torch.zeros(0, 15), torch.zeros(0, dtype=torch.long), torch.zeros(0, 3, dtype=torch.long))).shape == (0, 16)
    assert NoEncoder()(_batch(feats, torch.ones(5), torch.zeros(5, 3, dtype=torch.long))).shape == (5, 0)
    assert enc.out_channels == 16 and NoEncoder.out_channels == 0


def test_bad_features_and_options() -> None:
    with pytest.raises(DataError, match=r"voxel_features must be \[V, 15\]"):
        NDTEncoder(width=8)(_batch(torch.rand(2, 12), torch.ones(2), torch.zeros(2, 3, dtype=torch.long)))
    with pytest.raises(ConfigError, match="z_scale"):
        NDTEncoder(z_scale=0.0)


def test_subcell_inputs_place_the_mean_inside_its_output_cell() -> None:
    from ragno.data.grid import BEVGrid
    from ragno.models.encoders import subcell_inputs

    grid = BEVGrid(x_range=(0.0, 8.0), y_range=(-4.0, 4.0), cell=0.25, out_stride=4)  # output cells of 1 m
    feats = torch.zeros(3, 15)
    feats[:, 0:2] = torch.tensor([[0.5, 0.5], [2.9, -3.2], [7.99, 3.0]])
    out = subcell_inputs(feats, grid)
    torch.testing.assert_close(out, torch.tensor([[0.0, 0.0], [0.4, 0.3], [0.49, -0.5]]), rtol=0, atol=1e-5)

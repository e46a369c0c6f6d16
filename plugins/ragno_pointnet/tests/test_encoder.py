"""PointNetEncoder: per-point inputs by hand, shapes, gradients, masking, and the missing max_group error."""

from __future__ import annotations

import pytest
import torch
from ragno_pointnet.encoder import NUM_POINT_INPUTS, PointNetEncoder, point_inputs

from ragno.data.grid import BEVGrid
from ragno.errors import ConfigError, DataError
from ragno.structures import Batch


def _batch(points: torch.Tensor | None, mask: torch.Tensor | None, coords: torch.Tensor) -> Batch:
    v = coords.shape[0]
    return Batch(
        images=torch.zeros(1, 3, 8, 8),
        image_sizes=torch.tensor([[8, 8]]),
        lidar_to_image=torch.zeros(1, 3, 4),
        voxel_features=torch.zeros(v, 15),
        voxel_num_points=mask.sum(1) if mask is not None else torch.ones(v, dtype=torch.long),
        voxel_coords=coords,
        main_pixels=torch.zeros(v, 2),
        boxes=[],
        dontcare=[],
        infos=[],
        grouped_points=points,
        grouped_mask=mask,
    )


def _random(v: int = 6, k: int = 5, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Voxels of a 4 x 4 m grid (0.5 m cells) with 1..k real points each, padding zero."""
    g = torch.Generator().manual_seed(seed)
    coords = torch.stack([torch.zeros(v, dtype=torch.long), torch.arange(v) % 8, torch.arange(v) // 8], 1)
    centre = torch.stack([coords[:, 1] * 0.5 + 0.25, coords[:, 2] * 0.5 - 2.0 + 0.25], 1)
    pts = torch.cat([centre[:, None, :] + (torch.rand(v, k, 2, generator=g) - 0.5) * 0.5, torch.rand(v, k, 2, generator=g)], 2)
    counts = torch.arange(v) % k + 1
    mask = torch.arange(k)[None, :] < counts[:, None]
    return pts * mask[..., None], mask, coords


GRID = BEVGrid((0.0, 4.0), (-2.0, 2.0), 0.5, 4)


def test_point_inputs_by_hand() -> None:
    grid = BEVGrid()  # 0.0625 m cells over x [0, 50), y [-25, 25)
    # cell (10, 400): centre x = 10.5 * 0.0625 = 0.65625, y = -25 + 400.5 * 0.0625 = 0.03125
    pts = torch.tensor([[[0.64, 0.01, -0.5, 0.25], [0.68, 0.05, 0.5, 0.75], [9.0, 9.0, 9.0, 9.0]]])
    mask = torch.tensor([[True, True, False]])
    x = point_inputs(pts, mask, torch.tensor([[0, 10, 400]]), grid, z_offset=-1.0, z_scale=2.0)
    assert x.shape == (1, 3, NUM_POINT_INPUTS)
    c = 0.0625
    # mean of the two real points: (0.66, 0.03, 0.0); the padded third is ignored
    expected0 = [(0.64 - 0.66) / c, (0.01 - 0.03) / c, (-0.5 - 0.0) / 2.0,
                 (0.64 - 0.65625) / c, (0.01 - 0.03125) / c, (-0.5 + 1.0) / 2.0, 0.25,
                 0.65625 / 50 * 2 - 1, (0.03125 + 25) / 50 * 2 - 1]
    expected1 = [(0.68 - 0.66) / c, (0.05 - 0.03) / c, 0.5 / 2.0,
                 (0.68 - 0.65625) / c, (0.05 - 0.03125) / c, (0.5 + 1.0) / 2.0, 0.75,
                 0.65625 / 50 * 2 - 1, (0.03125 + 25) / 50 * 2 - 1]
    torch.testing.assert_close(x[0, 0], torch.tensor(expected0), atol=1e-5, rtol=0)
    torch.testing.assert_close(x[0, 1], torch.tensor(expected1), atol=1e-5, rtol=0)


def test_shapes_and_gradients() -> None:
    pts, mask, coords = _random()
    pts.requires_grad_(True)
    enc = PointNetEncoder(GRID, width=8, hidden=16, layers=2)
    out = enc(_batch(pts, mask, coords))
    assert enc.out_channels == 8 and out.shape == (6, 8) and out.dtype == torch.float32
    out.square().sum().backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in enc.parameters())
    assert (pts.grad[mask].abs().sum(1) > 0).any()
    assert (pts.grad[~mask] == 0).all()  # padding gets no gradient: it never enters the network


def test_padding_and_point_order_do_not_matter() -> None:
    pts, mask, coords = _random()
    enc = PointNetEncoder(GRID, width=8, hidden=16).eval()
    ref = enc(_batch(pts, mask, coords))
    junk = torch.where(mask[..., None], pts, torch.full_like(pts, 1e3))
    torch.testing.assert_close(enc(_batch(junk, mask, coords)), ref)
    perm = torch.randperm(pts.shape[1], generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(enc(_batch(pts[:, perm], mask[:, perm], coords)), ref)


def test_no_voxels_and_single_voxel_in_training() -> None:
    enc = PointNetEncoder(GRID, width=4, hidden=8).train()
    empty = enc(_batch(torch.zeros(0, 5, 4), torch.zeros(0, 5, dtype=torch.bool), torch.zeros(0, 3, dtype=torch.long)))
    assert empty.shape == (0, 4)
    pts, mask, coords = _random(v=1)
    assert enc(_batch(pts, mask, coords)).shape == (1, 4)


def test_missing_grouped_points_names_voxel_max_group() -> None:
    _, _, coords = _random()
    with pytest.raises(ConfigError, match=r"voxel\.max_group"):
        PointNetEncoder(GRID, width=4)(_batch(None, None, coords))


def test_grouped_points_of_the_wrong_shape() -> None:
    pts, mask, coords = _random()
    with pytest.raises(DataError, match="grouped_points must be"):
        PointNetEncoder(GRID, width=4)(_batch(pts[:3], mask[:3], coords))


def test_config_directory_is_shipped() -> None:
    from importlib import resources

    import ragno_pointnet

    assert ragno_pointnet.CONFIG_DIR == "pkg://ragno_pointnet.conf"
    text = (resources.files("ragno_pointnet.conf") / "encoder" / "pointnet.yaml").read_text()
    assert "_target_: ragno_pointnet.encoder.PointNetEncoder" in text and "name: pointnet" in text

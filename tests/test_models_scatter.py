"""Per-voxel features to the dense BEV map."""

from __future__ import annotations

import pytest
import torch

from ragno.data.errors import DataError
from ragno.models.scatter import scatter_to_bev


def test_features_land_on_their_cells() -> None:
    feats = torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]], requires_grad=True)
    coords = torch.tensor([[0, 0, 0], [1, 2, 3], [0, 4, 1]])
    bev = scatter_to_bev(feats, coords, batch_size=2, nx=5, ny=4)
    assert bev.shape == (2, 2, 5, 4) and bev.is_contiguous(memory_format=torch.channels_last)
    assert bev[0, :, 0, 0].tolist() == [1.0, 2.0]
    assert bev[1, :, 2, 3].tolist() == [3.0, 4.0]
    assert bev[0, :, 4, 1].tolist() == [5.0, 6.0]
    assert bev.abs().sum().item() == 21.0  # nothing else is non-zero
    (bev * torch.arange(bev.numel()).view(2, 2, 5, 4)).sum().backward()
    # d/dfeat = the flat index of the cell: b * 40 + c * 20 + ix * 4 + iy
    assert feats.grad.tolist() == [[0.0, 20.0], [51.0, 71.0], [17.0, 37.0]]


def test_empty_and_bad_coords() -> None:
    assert scatter_to_bev(torch.zeros(0, 3), torch.zeros(0, 3, dtype=torch.long), 2, 4, 4).shape == (2, 3, 4, 4)
    with pytest.raises(DataError, match="must lie in"):
        scatter_to_bev(torch.ones(1, 3), torch.tensor([[0, 4, 0]]), 1, 4, 4)
    with pytest.raises(DataError, match="must lie in"):
        scatter_to_bev(torch.ones(1, 3), torch.tensor([[1, 0, 0]]), 1, 4, 4)
    with pytest.raises(DataError, match=r"\[V, 3\]"):
        scatter_to_bev(torch.ones(2, 3), torch.tensor([[0, 0, 0]]), 1, 4, 4)

"""Decoding a hand-made heatmap into square proposals."""

from __future__ import annotations

import math

import pytest
import torch

from ragno.data.grid import BEVGrid
from ragno.errors import ConfigError, DataError
from ragno.models.decode import decode, local_maxima

GRID = BEVGrid(x_range=(0, 8), y_range=(-4, 4), cell=0.25)  # 32 x 32 input cells, output 8 x 8 of 1 m


def _maps() -> tuple[torch.Tensor, torch.Tensor]:
    heat = torch.full((1, 3, 8, 8), -10.0)
    heat[0, 0, 2, 3] = 3.0  # car peak
    heat[0, 0, 2, 4] = 2.0  # its neighbour: not a local maximum
    heat[0, 1, 6, 1] = 1.0  # pedestrian peak
    heat[0, 2, 5, 5] = 0.0  # cyclist peak
    heat[0, 2, 0, 7] = -1.0  # cyclist peak, lower
    reg = torch.zeros(1, 3, 8, 8)
    reg[0, :, 2, 3] = torch.tensor([0.2, -0.1, 4.0])
    reg[0, :, 6, 1] = torch.tensor([-0.3, 0.4, 1.0])
    reg[0, :, 5, 5] = torch.tensor([0.0, 0.0, -0.5])  # negative side: clamped to 0
    reg[0, :, 0, 7] = torch.tensor([0.1, 0.1, 2.0])
    return heat, reg


def test_peaks_scores_squares() -> None:
    heat, reg = _maps()
    (p,) = decode(heat, reg, GRID, top_k=20, min_score=0.1)
    assert len(p) == 4
    assert p.label.tolist() == [0, 1, 2, 2]
    torch.testing.assert_close(p.score, torch.tensor([1 / (1 + math.exp(-s)) for s in (3.0, 1.0, 0.0, -1.0)]))
    # cell (2, 3) centre: x = 2.5, y = -4 + 3.5 = -0.5; centre = cell centre - (dx, dy)
    torch.testing.assert_close(p.center, torch.tensor([[2.3, -0.4], [6.8, -2.9], [5.5, 1.5], [0.4, 3.4]]))
    torch.testing.assert_close(p.side, torch.tensor([4.0, 1.0, 0.0, 2.0]))
    torch.testing.assert_close(p.bev_boxes[0], torch.tensor([0.3, -2.4, 4.3, 1.6]))


def test_top_k_and_per_class() -> None:
    heat, reg = _maps()
    (p,) = decode(heat, reg, GRID, top_k=2)
    assert p.label.tolist() == [0, 1] and len(p) == 2
    (q,) = decode(heat, reg, GRID, top_k=1, per_class=True)
    assert q.label.tolist() == [0, 1, 2]  # the best of each class, by decreasing score
    torch.testing.assert_close(q.center[2], torch.tensor([5.5, 1.5]))


def test_batch_and_plateau() -> None:
    heat, reg = _maps()
    heat2 = torch.cat([heat, torch.full_like(heat, -10.0)])
    heat2[1, 1, 0, 0] = 5.0
    res = decode(heat2, torch.cat([reg, reg]), GRID, top_k=3, min_score=0.1)
    assert [len(r) for r in res] == [3, 1]
    assert res[1].label.tolist() == [1] and res[1].center.tolist() == [[0.5, -3.5]]
    # a plateau: every equal cell is its own local maximum
    assert bool(local_maxima(torch.zeros(1, 1, 3, 3)).all())
    m = local_maxima(torch.tensor([[[[0.0, 1.0, 0.5], [0.2, 0.1, 0.0], [0.3, 0.0, 0.4]]]]))
    assert m.flatten().tolist() == [False, True, False, False, False, False, True, False, True]


def test_wrong_shapes() -> None:
    with pytest.raises(DataError, match="do not fit the grid"):
        decode(torch.zeros(1, 3, 4, 4), torch.zeros(1, 3, 4, 4), GRID)
    with pytest.raises(ConfigError, match="top_k"):
        decode(torch.zeros(1, 3, 8, 8), torch.zeros(1, 3, 8, 8), GRID, top_k=0)

"""Heatmap, regression and positive targets on the output grid, against hand-computed values."""

from __future__ import annotations

import math

import pytest
import torch
from omegaconf import OmegaConf

from ragno.data.grid import BEVGrid
from ragno.data.targets import TargetBuilder, build_targets, gaussian_radius
from ragno.errors import ConfigError, DataError
from ragno.structures import IGNORE, Boxes

GRID = BEVGrid()  # paper grid: 200 x 200 output cells of 0.25 m, x in [0, 50), y in [-25, 25)
CAR = [3.9, 1.6, 1.5]
PED = [0.8, 0.6, 1.7]


def boxes(centres: list[list[float]], sizes: list[list[float]], labels: list[int]) -> Boxes:
    n = len(centres)
    return Boxes.create(
        torch.tensor(centres, dtype=torch.float32).reshape(n, 3),
        torch.tensor(sizes, dtype=torch.float32).reshape(n, 3),
        torch.zeros(n),
        torch.tensor(labels, dtype=torch.long),
    )


def test_gaussian_radius_known_cases() -> None:
    # Square a x a, min_overlap 0.25: case 3 gives 2a(sqrt(o) - o) = a / 2; cases 1, 2 give
    # (2a + sqrt(1.6) a) / 2 = 1.632 a and 3a: the radius is a / 2.
    r = gaussian_radius(torch.tensor([8.0, 2.0]), torch.tensor([8.0, 2.0]), 0.25)
    assert torch.allclose(r, torch.tensor([4.0, 1.0]), atol=1e-5)
    # A KITTI car at 0.25 m cells: 15.6 x 6.4 cells, min_overlap 0.1:
    # r1 = (22 + sqrt(484 - 4 * 81.6873)) / 2 = 17.270, r2 = (44 + sqrt(1936 - 16 * 89.856)) / 2 = 33.161,
    # r3 = (-4.4 + sqrt(19.36 + 1.6 * 89.856)) / 2 = 4.1861.
    r = gaussian_radius(torch.tensor([15.6]), torch.tensor([6.4]), 0.1)
    assert abs(float(r) - 4.1861) < 1e-3
    assert torch.equal(gaussian_radius(torch.tensor([6.4]), torch.tensor([15.6]), 0.1), r)  # symmetric


def test_single_car_peak_neighbours_and_regression() -> None:
    t = build_targets(boxes([[10.1, 0.3, -0.9]], [CAR], [0]), GRID, 3)
    assert t.heatmap.shape == (3, 200, 200) and t.regression.shape == (3, 200, 200) and t.positive.shape == (200, 200)
    # Centre cell: ix = floor(10.1 / 0.25) = 40, iy = floor((0.3 + 25) / 0.25) = 101.
    hm = t.heatmap[0]
    assert hm[40, 101].item() == 1.0 and float(hm.max()) == 1.0
    assert int((hm == 1.0).sum()) == 1
    # radius floor(4.186) = 4, sigma = 9 / 6 = 1.5: value exp(-d^2 / 4.5) in the 9 x 9 square.
    assert hm[41, 101].item() == pytest.approx(math.exp(-1 / 4.5), rel=1e-6)
    assert hm[38, 103].item() == pytest.approx(math.exp(-8 / 4.5), rel=1e-6)
    assert hm[44, 105].item() == pytest.approx(math.exp(-32 / 4.5), rel=1e-6)
    assert hm[45, 101].item() == 0.0 and hm[40, 96].item() == 0.0
    assert int((hm > 0).sum()) == 81
    assert float(t.heatmap[1:].abs().sum()) == 0.0
    # Regression at the cell (centre (10.125, 0.375)): dx = 0.025, dy = 0.075, s = hypot(3.9, 1.6).
    assert t.positive.nonzero().tolist() == [[40, 101]]
    assert torch.allclose(t.regression[:, 40, 101], torch.tensor([0.025, 0.075, math.hypot(3.9, 1.6)]), atol=1e-5)
    assert int((t.regression != 0).any(dim=0).sum()) == 1
    assert t.num_outside == 0


def test_small_object_uses_min_radius() -> None:
    t = build_targets(boxes([[20.0, -3.0, -0.8]], [PED], [1]), GRID, 3)
    ix, iy = 80, 88  # 20 / 0.25; (-3 + 25) / 0.25
    hm = t.heatmap[1]
    assert hm[ix, iy].item() == 1.0
    # footprint 3.2 x 2.4 cells -> radius < 2 -> min_radius 2, sigma 5 / 6.
    assert float(gaussian_radius(torch.tensor([3.2]), torch.tensor([2.4]), 0.1)) < 2
    assert hm[ix + 1, iy].item() == pytest.approx(math.exp(-1 / (2 * (5 / 6) ** 2)), rel=1e-6)
    assert hm[ix + 2, iy + 2].item() == pytest.approx(math.exp(-8 / (2 * (5 / 6) ** 2)), rel=1e-6)
    assert hm[ix + 3, iy].item() == 0.0 and int((hm > 0).sum()) == 25
    big = TargetBuilder(GRID, num_classes=3, min_radius=3)(boxes([[20.0, -3.0, -0.8]], [PED], [1]))
    assert int((big.heatmap[1] > 0).sum()) == 49


def test_two_objects_of_one_class_take_the_max() -> None:
    # Cars at cells (40, 101) and (42, 101): both peaks 1, overlap is the max, not the sum.
    t = build_targets(boxes([[10.1, 0.3, 0], [10.6, 0.3, 0]], [CAR, CAR], [0, 0]), GRID, 3)
    hm = t.heatmap[0]
    assert hm[40, 101].item() == 1.0 and hm[42, 101].item() == 1.0
    assert hm[41, 101].item() == pytest.approx(math.exp(-1 / 4.5), rel=1e-6)
    assert hm[43, 101].item() == pytest.approx(math.exp(-1 / 4.5), rel=1e-6)
    assert hm[39, 101].item() == pytest.approx(math.exp(-1 / 4.5), rel=1e-6)
    assert float(hm.max()) == 1.0
    assert sorted(t.positive.nonzero().tolist()) == [[40, 101], [42, 101]]
    assert torch.allclose(t.regression[:2, 42, 101], torch.tensor([10.625 - 10.6, 0.075]), atol=1e-5)


def test_two_objects_in_one_cell_keep_the_nearer_regression() -> None:
    # Both in cell (40, 101), centre (10.125, 0.375). The pedestrian is nearer to it.
    t = build_targets(boxes([[10.1, 0.3, 0], [10.13, 0.37, 0]], [CAR, PED], [0, 1]), GRID, 3)
    assert t.heatmap[0, 40, 101].item() == 1.0 and t.heatmap[1, 40, 101].item() == 1.0
    assert t.positive.nonzero().tolist() == [[40, 101]]
    assert torch.allclose(t.regression[:, 40, 101], torch.tensor([-0.005, 0.005, 1.0]), atol=1e-5)
    # Order does not matter; an exact tie goes to the lower box index.
    t2 = build_targets(boxes([[10.13, 0.37, 0], [10.1, 0.3, 0]], [PED, CAR], [1, 0]), GRID, 3)
    assert torch.equal(t2.regression, t.regression)
    tie = build_targets(boxes([[10.1, 0.3, 0], [10.1, 0.3, 0]], [CAR, PED], [0, 1]), GRID, 3)
    assert tie.regression[2, 40, 101].item() == pytest.approx(math.hypot(3.9, 1.6), rel=1e-6)
    tie = build_targets(boxes([[10.1, 0.3, 0], [10.1, 0.3, 0]], [PED, CAR], [1, 0]), GRID, 3)
    assert tie.regression[2, 40, 101].item() == pytest.approx(1.0, rel=1e-6)


def test_ignore_and_outside_boxes_give_no_target() -> None:
    b = boxes(
        [[10.1, 0.3, 0], [60.0, 0.0, 0], [-1.0, 0.0, 0], [5.0, 30.0, 0], [70.0, 0.0, 0]],
        [CAR] * 5,
        [IGNORE, 0, 2, 1, IGNORE],
    )
    t = build_targets(b, GRID, 3)
    assert float(t.heatmap.abs().sum()) == 0.0 and float(t.regression.abs().sum()) == 0.0
    assert not bool(t.positive.any())
    assert t.num_outside == 3  # the IGNORE box outside is not counted


def test_ignore_boxes_mark_their_cells() -> None:
    """The cells whose centre lies inside an IGNORE box's rotated footprint (+ half a cell) form the mask;
    a class box's cells are not in it, and ignore=False (or no IGNORE box) gives none."""
    import math as m

    # a truck 8 m x 2 m turned by 90 degrees at (20.05, 5.05) (no cell centre on its edges), and a car
    both = Boxes.create(torch.tensor([[20.05, 5.05, 0.0], [10.1, 0.3, 0.0]]), torch.tensor([[8.0, 2.0, 3.0], CAR]),
                        torch.tensor([m.pi / 2, 0.0]), torch.tensor([IGNORE, 0]))
    car = boxes([[10.1, 0.3, 0]], [CAR], [0])
    t = build_targets(both, GRID, 3)
    assert t.ignore is not None and t.ignore.shape == (200, 200)
    ix, iy = torch.nonzero(t.ignore, as_tuple=True)
    xc, yc = GRID.cell_center(ix, iy, out=True)
    # turned by 90 degrees: 2 m along x, 8 m along y, each side half a 0.25 m cell wider
    assert float(xc.min()) >= 20.05 - 1.125 and float(xc.max()) <= 20.05 + 1.125
    assert float(yc.min()) >= 5.05 - 4.125 and float(yc.max()) <= 5.05 + 4.125
    assert int(t.ignore.sum()) == 9 * 33  # cell centres (.125 + k / 4) inside [18.925, 21.175] x [0.925, 9.175]
    assert not bool(t.ignore[t.positive].any())
    assert bool(t.positive.any()) and float(t.heatmap.max()) == 1.0  # the car still has its target
    assert build_targets(both, GRID, 3, ignore=False).ignore is None
    assert build_targets(car, GRID, 3).ignore is None


def test_empty_boxes() -> None:
    t = TargetBuilder()(Boxes.empty())
    assert t.heatmap.shape == (3, 200, 200) and float(t.heatmap.sum()) == 0.0
    assert t.regression.shape == (3, 200, 200) and not bool(t.positive.any()) and t.num_outside == 0


def test_gaussian_is_clipped_at_the_grid_edge() -> None:
    t = build_targets(boxes([[0.05, -24.9, 0], [49.99, 24.99, 0]], [CAR, CAR], [2, 2]), GRID, 3)
    hm = t.heatmap[2]
    assert hm[0, 0].item() == 1.0 and hm[199, 199].item() == 1.0
    assert int((hm > 0).sum()) == 2 * 25  # 5 x 5 of each 9 x 9 square falls inside


def test_builder_accepts_grid_arguments_and_checks_labels() -> None:
    voxel_cfg = OmegaConf.create(
        {"_target_": "x.Voxelizer", "x_range": [0, 20], "y_range": [-10, 10], "cell": 0.1,
         "out_stride": 2, "max_group": 4}
    )
    tb = TargetBuilder(voxel_cfg, num_classes=2)
    assert tb.grid == BEVGrid((0, 20), (-10, 10), 0.1, 2)
    t = tb(boxes([[1.05, 0.05, 0]], [PED], [1]))
    assert t.heatmap.shape == (2, 100, 100) and t.heatmap[1, 5, 50].item() == 1.0
    with pytest.raises(DataError, match="labels"):
        tb(boxes([[1.0, 0.0, 0]], [PED], [2]))
    with pytest.raises(ConfigError, match="min_overlap"):
        TargetBuilder(min_overlap=1.5)


def test_many_boxes_match_one_at_a_time() -> None:
    g = torch.Generator().manual_seed(0)
    n = 30
    centre = torch.stack([torch.rand(n, generator=g) * 50, torch.rand(n, generator=g) * 50 - 25, torch.zeros(n)], 1)
    size = torch.rand(n, 3, generator=g) * 4 + 0.3
    label = torch.randint(0, 3, (n,), generator=g)
    b = Boxes.create(centre, size, torch.zeros(n), label)
    t = build_targets(b, GRID, 3)
    singles = [build_targets(b.select(torch.tensor([i])), GRID, 3) for i in range(n)]
    for c in range(3):
        maps = [s.heatmap[c] for s, lab in zip(singles, label.tolist()) if lab == c]
        expect = torch.stack(maps).amax(0) if maps else torch.zeros(200, 200)
        assert torch.equal(t.heatmap[c], expect)
    assert torch.equal(t.positive, torch.stack([s.positive for s in singles]).any(0))

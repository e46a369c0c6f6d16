"""Column voxels: NDT features, main points, borders, grouping, precision, against a slow reference."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from ragno.data.grid import BEVGrid
from ragno.data.io import read_point_file
from ragno.data.voxelize import Voxelizer, voxelize
from ragno.geometry import project

from factories import kitti_like_projection, make_sample

GRID = BEVGrid()  # x [0, 50), y [-25, 25), 0.0625 m cells, 800 x 800
P = kitti_like_projection()
NEAR = 1e-6  # m: distances to the mean closer than this may be ordered either way in float32


def cloud(*xyz: tuple[float, float, float]) -> torch.Tensor:
    """Points (x, y, z) with intensity = index / 100, Tensor[N, 4]."""
    pts = torch.tensor(xyz, dtype=torch.float32).reshape(-1, 3)
    return torch.cat([pts, torch.arange(len(pts), dtype=torch.float32)[:, None] / 100], dim=1)


def reference(points: torch.Tensor, grid: BEVGrid) -> dict[int, dict]:
    """Slow float64 voxelisation keyed by linear cell index: one Python loop over the points."""
    voxels: dict[int, list[int]] = {}
    for i, (x, y, z, _) in enumerate(points.tolist()):
        ix = math.floor((x - grid.x_range[0]) / grid.cell)
        iy = math.floor((y - grid.y_range[0]) / grid.cell)
        if 0 <= ix < grid.nx and 0 <= iy < grid.ny:
            voxels.setdefault(ix * grid.ny + iy, []).append(i)
    out = {}
    for lin, idx in sorted(voxels.items()):
        q = points[idx, :3].double()
        mean = q.mean(0)
        d = q - mean
        cov = d.T @ d / len(idx)
        r = d.norm(dim=1)
        out[lin] = dict(
            idx=idx,
            features=torch.cat([mean, cov[[0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]], q.min(0).values, q.max(0).values]),
            dist=r,
        )
    return out


def check_against_reference(points: torch.Tensor, grid: BEVGrid = GRID, max_group: int | None = None) -> None:
    vox = voxelize(points, P, grid, max_group)
    ref = reference(points, grid)
    lins = list(ref)
    assert len(vox) == len(ref)
    assert (vox.coords[:, 0] * grid.ny + vox.coords[:, 1]).tolist() == lins
    assert vox.num_outside == len(points) - sum(len(r["idx"]) for r in ref.values())
    expected_pv = torch.full((len(points),), -1, dtype=torch.long)
    for v, r in enumerate(ref.values()):
        expected_pv[r["idx"]] = v
        assert vox.num_points[v] == len(r["idx"])
        # The closest point in float64, exact ties to the lowest index; voxels whose two closest
        # differ by less than float32 can resolve (1 um) are skipped.
        rmin = r["dist"].min()
        if not ((r["dist"] > rmin) & (r["dist"] < rmin + NEAR)).any():
            main = min(i for i, d in zip(r["idx"], r["dist"]) if d == rmin)
            assert torch.equal(vox.main_point[v], points[main, :3]), f"voxel {v}"
    assert torch.equal(vox.point_voxel, expected_pv)
    feats = torch.stack([r["features"] for r in ref.values()])
    torch.testing.assert_close(vox.features.double(), feats, rtol=1e-5, atol=2e-6)
    if max_group:
        for v, r in enumerate(ref.values()):
            k = min(len(r["idx"]), max_group)
            assert torch.equal(vox.grouped[v, :k], points[r["idx"][:k]])
            assert vox.grouped_mask[v].tolist() == [True] * k + [False] * (max_group - k)
            assert not vox.grouped[v, k:].any()


def test_three_points_hand_computed() -> None:
    # One cell (ix 0, iy 400): x 0.01/0.03/0.05, y 0.01/0.01/0.04, z -1/-0.5/0, listed out of order,
    # plus a point in another cell.
    pts = cloud((0.05, 0.04, 0.0), (10.0, 3.0, 1.0), (0.01, 0.01, -1.0), (0.03, 0.01, -0.5))
    vox = voxelize(pts, P, GRID)
    assert len(vox) == 2
    assert vox.coords.tolist() == [[0, 400], [160, 448]]
    assert vox.num_points.tolist() == [3, 1]
    # mean (0.03, 0.02, -0.5); deviations x (0.02, -0.02, 0), y (0.02, -0.01, -0.01), z (0.5, -0.5, 0)
    expected = [0.03, 0.02, -0.5,
                0.0008 / 3, 0.0006 / 3, 0.02 / 3, 0.0006 / 3, 0.015 / 3, 0.5 / 3,
                0.01, 0.01, -1.0, 0.05, 0.04, 0.0]
    torch.testing.assert_close(vox.features[0], torch.tensor(expected), rtol=1e-5, atol=1e-7)
    # squared distances to the mean: 0.2508, 0.2505, 0.0001 -> the third point listed
    assert vox.main_point[0].tolist() == pts[3, :3].tolist()
    assert vox.point_voxel.tolist() == [0, 1, 0, 0]
    assert vox.num_outside == 0
    assert vox.features.is_contiguous()


def test_single_point_voxel_has_zero_covariance() -> None:
    pts = cloud((49.97, -24.99, -1.73))
    vox = voxelize(pts, P, GRID)
    f = vox.features[0]
    assert f[:3].tolist() == pts[0, :3].tolist()
    assert f[3:9].tolist() == [0.0] * 6
    assert f[9:12].tolist() == pts[0, :3].tolist() and f[12:15].tolist() == pts[0, :3].tolist()
    assert vox.main_point[0].tolist() == pts[0, :3].tolist()
    assert vox.coords.tolist() == [[799, 0]]


def test_main_point_tie_goes_to_lowest_index() -> None:
    # Two points at the same distance from their mean (every pair is a tie), after a third
    # point in another cell so that the tied pair sits at indices 1 and 2.
    pair = [(5.01, 0.01, -1.0), (5.05, 0.05, -1.2)]
    pts = cloud((20.0, 0.0, 0.0), *pair)
    assert voxelize(pts, P, GRID).main_point[0].tolist() == pts[1, :3].tolist()
    swapped = cloud((20.0, 0.0, 0.0), *pair[::-1])
    assert voxelize(swapped, P, GRID).main_point[0].tolist() == swapped[1, :3].tolist()
    # Four points: two tied at the centre's distance 0.01, two farther; the tied ones are 2 and 3.
    quad = cloud((1.03, 0.02, 0.5), (1.01, 0.02, 0.5), (1.02, 0.03, 0.5), (1.02, 0.01, 0.5), (1.02, 0.02, 0.9), (1.02, 0.02, 0.1))
    # mean (1.02, 0.02, 0.5): points 0-3 at 0.01, points 4-5 at 0.4 -> lowest index of the ties: 0
    assert voxelize(quad, P, GRID).main_point[0].tolist() == quad[0, :3].tolist()


def test_voxels_sorted_by_linear_cell_index() -> None:
    cells = [(5, 10), (2, 700), (5, 3), (0, 0), (2, 700)]
    xyz = [((ix + 0.5) * 0.0625, -25 + (iy + 0.5) * 0.0625, 0.0) for ix, iy in cells]
    vox = voxelize(cloud(*xyz), P, GRID)
    assert vox.coords.tolist() == [[0, 0], [2, 700], [5, 3], [5, 10]]
    assert vox.point_voxel.tolist() == [3, 1, 2, 0, 1]
    assert vox.num_points.tolist() == [1, 2, 1, 1]


def test_cell_and_search_space_borders() -> None:
    below_50 = float(torch.nextafter(torch.tensor(50.0), torch.tensor(0.0)))  # 50 - 1 float32 ulp
    below_25 = float(torch.nextafter(torch.tensor(25.0), torch.tensor(0.0)))
    pts = cloud(
        (0.0, 0.0, 0.0),         # x = 0 included: cell 0
        (0.0625, 0.0, 0.0),      # on a cell border: the upper cell
        (0.125, -25.0, 0.0),     # y = -25 included: iy 0
        (below_50, 0.0, 0.0),    # just below x = 50 (in float32): last cell
        (1.0, 24.99, 0.0),       # last cell in y
        (2.0, below_25, 0.0),    # y + 25 rounds to 50 in float32: cell 800, outside (as cell_index)
        (50.0, 0.0, 0.0),        # x = 50 excluded
        (1.0, 25.0, 0.0),        # y = 25 excluded
        (-1e-6, 0.0, 0.0),       # x < 0 excluded
        (1.0, -25.000002, 0.0),  # y < -25 excluded
    )
    vox = voxelize(pts, P, GRID)
    ix_iy = {i: tuple(vox.coords[v].tolist()) for i, v in enumerate(vox.point_voxel.tolist()) if v >= 0}
    assert ix_iy == {0: (0, 400), 1: (1, 400), 2: (2, 0), 3: (799, 400), 4: (16, 799)}
    assert vox.point_voxel[5:].tolist() == [-1] * 5
    assert vox.num_outside == 5
    # The same cells as BEVGrid.cell_index.
    inside = vox.point_voxel >= 0
    ix, iy = GRID.cell_index(pts[inside])
    assert torch.equal(torch.stack([ix, iy], 1), vox.coords[vox.point_voxel[inside]])


def test_outside_and_non_finite_points_are_counted() -> None:
    pts = cloud((10.0, 0.0, 0.0), (60.0, 0.0, 0.0), (10.0, 30.0, 0.0), (float("nan"), 0.0, 0.0),
                (10.0, 0.0, float("inf")), (10.0, 0.01, 1.0))
    vox = voxelize(pts, P, GRID)
    assert vox.num_outside == 4
    assert vox.point_voxel.tolist() == [0, -1, -1, -1, -1, 0]
    assert vox.num_points.tolist() == [2]
    assert torch.isfinite(vox.features).all()


@pytest.mark.parametrize("max_group", [None, 4])
def test_empty_input_gives_empty_voxels(max_group: int | None) -> None:
    for pts in (torch.zeros(0, 4), cloud((-5.0, 0.0, 0.0), (70.0, 0.0, 0.0))):
        vox = voxelize(pts, P, GRID, max_group)
        assert len(vox) == 0
        assert vox.features.shape == (0, 15) and vox.num_points.shape == (0,)
        assert vox.coords.shape == (0, 2) and vox.main_point.shape == (0, 3) and vox.main_pixel.shape == (0, 2)
        assert vox.point_voxel.tolist() == [-1] * len(pts)
        assert vox.num_outside == len(pts)
        if max_group:
            assert vox.grouped.shape == (0, 4, 4) and vox.grouped_mask.shape == (0, 4)
        else:
            assert vox.grouped is None and vox.grouped_mask is None


def test_grouped_points_first_k_in_input_order() -> None:
    a = [(3.01 + 0.01 * i, 0.01, 0.1 * i) for i in range(5)]
    pts = cloud(a[0], (7.0, 1.0, 1.0), a[1], a[2], a[3], a[4])
    vox = voxelize(pts, P, GRID, max_group=3)
    assert vox.grouped.shape == (2, 3, 4)
    assert torch.equal(vox.grouped[0], pts[[0, 2, 3]])
    assert torch.equal(vox.grouped[1, 0], pts[1]) and not vox.grouped[1, 1:].any()
    assert vox.grouped_mask.tolist() == [[True, True, True], [True, False, False]]
    assert vox.num_dropped_group == 2
    # Features still use every point.
    assert vox.num_points.tolist() == [5, 1]
    assert vox.features[0, 14].item() == pytest.approx(0.4)


def test_float32_precision_far_from_origin() -> None:
    # 200 points within 1 mm of (49.97, 24.97, -1.7) and a 2 m column of 100 points at (49.88, -24.93):
    # E[x^2] - E[x]^2 in float32 would lose every digit of these variances.
    g = torch.Generator().manual_seed(3)
    tight = torch.tensor([49.97, 24.97, -1.7]) + 1e-3 * torch.rand(200, 3, generator=g)
    column = torch.tensor([49.88, -24.93, -1.0]) + torch.rand(100, 3, generator=g) * torch.tensor([0.05, 0.05, 2.0])
    pts = torch.cat([torch.cat([tight, column]), torch.rand(300, 1, generator=g)], dim=1)
    vox = voxelize(pts, P, GRID)
    ref = reference(pts, GRID)
    assert len(vox) == 2
    feats = torch.stack([r["features"] for r in ref.values()])
    # means to float32 resolution at 50 m, covariances to 1e-4 relative
    torch.testing.assert_close(vox.features[:, :3].double(), feats[:, :3], rtol=0, atol=4e-6)
    torch.testing.assert_close(vox.features[:, 3:9].double(), feats[:, 3:9], rtol=1e-4, atol=1e-12)
    assert torch.equal(vox.features[:, 9:].double(), feats[:, 9:])  # min / max are input values
    x = pts[:200, 0]
    naive = (x * x).mean() - x.mean() ** 2
    assert abs(naive.item() - feats[1, 3].item()) > 10 * feats[1, 3].item()  # why two passes are needed


def test_main_pixel_is_projection_of_main_point() -> None:
    s = make_sample(num_points=3000, seed=1)
    vox = voxelize(s.points, s.lidar_to_image, GRID)
    uv, _ = project(vox.main_point, s.lidar_to_image)
    assert torch.equal(vox.main_pixel, uv)
    # the main point is one of the voxel's own points
    idx = (s.points[:, None, :3] == vox.main_point[None]).all(-1).float().argmax(0)
    assert torch.equal(vox.point_voxel[idx], torch.arange(len(vox)))


def random_cloud(n: int, seed: int, extent: float = 0.5) -> torch.Tensor:
    """Clustered points: few cells, many points per cell, some outside the grid."""
    g = torch.Generator().manual_seed(seed)
    centres = torch.tensor([[0.1, -24.9, -1.0], [25.0, 0.0, 0.5], [49.9, 24.9, 1.0], [49.98, -0.03, -2.0]])
    c = centres[torch.randint(0, len(centres), (n,), generator=g)]
    xyz = c + (torch.rand(n, 3, generator=g) - 0.5) * extent
    return torch.cat([xyz, torch.rand(n, 1, generator=g)], dim=1)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_clouds_match_slow_reference(seed: int) -> None:
    check_against_reference(random_cloud(400, seed), max_group=5 if seed else None)


def test_duplicate_points_and_other_grid() -> None:
    pts = random_cloud(300, 7, extent=2.0)
    pts = torch.cat([pts, pts[:40]])  # exact duplicates: ties at equal distance
    check_against_reference(pts, BEVGrid(x_range=(-10.0, 60.0), y_range=(-30.0, 30.0), cell=0.25, out_stride=4), max_group=3)


def test_permuted_input_gives_same_voxels() -> None:
    pts = random_cloud(800, 5, extent=0.6)
    perm = torch.randperm(len(pts), generator=torch.Generator().manual_seed(0))
    a = voxelize(pts, P, GRID)
    b = voxelize(pts[perm], P, GRID)
    assert torch.equal(a.coords, b.coords) and torch.equal(a.num_points, b.num_points)
    assert torch.equal(a.point_voxel[perm], b.point_voxel)
    torch.testing.assert_close(a.features, b.features, rtol=1e-5, atol=1e-6)
    # Main points agree wherever the closest point is not tied (float64 distances).
    ref = reference(pts, GRID)
    clear = torch.tensor([(r["dist"] <= r["dist"].min() + NEAR).sum() == 1 for r in ref.values()])
    assert clear.sum() > 10
    assert torch.equal(a.main_point[clear], b.main_point[clear])


def test_voxelizer_on_sample_and_bad_input() -> None:
    s = make_sample(num_points=500, seed=2)
    vz = Voxelizer(x_range=[0, 50], y_range=[-25, 25], cell=0.0625, out_stride=4, max_group=8)
    vox = vz(s)
    ref = voxelize(s.points, s.lidar_to_image, GRID, 8)
    assert torch.equal(vox.features, ref.features) and torch.equal(vox.grouped, ref.grouped)
    assert vz.grid == GRID
    with pytest.raises(ValueError, match="Tensor\\[P, 4\\]"):
        voxelize(torch.zeros(3, 3), P, GRID)
    with pytest.raises(ValueError, match="max_group"):
        Voxelizer(max_group=0)
    # float64 input is computed in float32
    assert voxelize(s.points.double(), s.lidar_to_image, GRID).features.dtype == torch.float32


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu() -> None:
    pts = random_cloud(5000, 11, extent=2.0)
    a = voxelize(pts, P, GRID, 4)
    b = voxelize(pts.cuda(), P.cuda(), GRID, 4)
    assert torch.equal(a.coords, b.coords.cpu()) and torch.equal(a.point_voxel, b.point_voxel.cpu())
    torch.testing.assert_close(a.features, b.features.cpu(), rtol=1e-5, atol=1e-6)
    assert torch.equal(a.grouped, b.grouped.cpu())


def kitti_scans(root: Path) -> list[Path]:
    files = sorted((root / "training" / "velodyne").glob("*.bin"))
    if not files:
        pytest.skip(f"no KITTI scans under {root}/training/velodyne")
    return files


@pytest.mark.real_data
def test_real_kitti_scans_invariants(kitti_root: Path) -> None:
    for path in kitti_scans(kitti_root):
        pts, _ = read_point_file(path, 4)
        vox = voxelize(pts, P, GRID, max_group=32)
        inside = vox.point_voxel >= 0
        assert int(inside.sum()) + vox.num_outside == len(pts), path
        ix, iy = GRID.cell_index(pts)
        in_grid = (ix >= 0) & (ix < GRID.nx) & (iy >= 0) & (iy < GRID.ny)
        assert torch.equal(in_grid, inside), path
        assert int(vox.num_points.sum()) == int(inside.sum()), path
        lin = vox.coords[:, 0] * GRID.ny + vox.coords[:, 1]
        assert (lin[1:] > lin[:-1]).all(), path
        assert torch.equal(torch.stack([ix, iy], 1)[inside], vox.coords[vox.point_voxel[inside]]), path
        f = vox.features
        assert (f[:, 9:12] <= f[:, :3]).all() and (f[:, :3] <= f[:, 12:15]).all(), path
        assert (f[:, [3, 6, 8]] >= 0).all(), path
        # each main point lies in its voxel's cell and is no farther from the mean than the
        # voxel's first point
        mx, my = GRID.cell_index(vox.main_point)
        assert torch.equal(torch.stack([mx, my], 1), vox.coords), path
        first = vox.grouped[:, 0, :3]
        d_main = (vox.main_point - f[:, :3]).norm(dim=1)
        d_first = (first - f[:, :3]).norm(dim=1)
        assert (d_main <= d_first + NEAR).all(), path
        assert vox.num_dropped_group == int((vox.num_points - 32).clamp(min=0).sum()), path


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # spconv's build helpers on import
def test_benchmark_runs_on_a_small_kitti_root(tmp_path: Path) -> None:
    from ragno.bench.preprocess import print_report, run
    from ragno.data.errors import DataError

    velo = tmp_path / "training" / "velodyne"
    velo.mkdir(parents=True)
    for i in range(2):
        random_cloud(3000, i, extent=3.0).numpy().tofile(velo / f"00000{i}.bin")
    result = run(str(tmp_path), repeats=2, spconv=False)
    assert [r["frame"] for r in result["scans"]] == ["000000", "000001"]
    assert set(result["median_ms"]) == {"ours", "ours_group"} and result["spconv_error"] == "not requested"
    assert all(0 < r["in_space"] < r["points"] and r["voxels"] > 0 and r["outside"] == 0 for r in result["scans"])
    print_report(result)
    try:
        import spconv.pytorch.utils  # noqa: F401
    except ImportError:
        pass
    else:
        with_sp = run(str(tmp_path), repeats=1, spconv=True)
        assert {"spconv_tight", "spconv_bound"} <= set(with_sp["median_ms"]) and with_sp["spconv_error"] is None
        print_report(with_sp)
    with pytest.raises(DataError, match="no KITTI scans"):
        run(str(tmp_path / "missing"))

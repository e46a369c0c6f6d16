"""Laser layers from scan order and from elevation: hand-made scans and every real KITTI frame."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from ragno.data.errors import DataError
from ragno.data.layers import (
    HDL64E_TABLE,
    elevation,
    layers_from_elevation,
    layers_from_order,
    recover_layers,
    rows_are_plausible,
)

from factories import is_full_scan, laser_rows_error, load_scan


def synthetic_scan(num_per_row: int = 90, ranges: tuple[float, ...] = (4.0, 9.0, 30.0), seed: int = 0) -> torch.Tensor:
    """A KITTI-like scan, Tensor[64 * num_per_row, 4]: rows top laser first, each sweeping azimuth
    0 -> 2pi counter-clockwise; the range depends on the azimuth (as in a scene: neighbouring
    lasers see the same things), cycling through ``ranges``; z from ``HDL64E_TABLE``."""
    g = torch.Generator().manual_seed(seed)
    table = torch.tensor(HDL64E_TABLE, dtype=torch.float64)
    az = torch.arange(num_per_row, dtype=torch.float64) * (2 * math.pi / num_per_row)
    r = torch.tensor(ranges, dtype=torch.float64)[torch.arange(num_per_row) % len(ranges)].expand(64, -1)
    z = r * torch.tan(torch.deg2rad(table[:, :1])) + table[:, 1:]
    reflectance = torch.rand(64, num_per_row, generator=g, dtype=torch.float64)
    pts = torch.stack([r * torch.cos(az), r * torch.sin(az), z, reflectance], -1)
    return pts.reshape(-1, 4).float()


def expected_rows(num_per_row: int = 90) -> torch.Tensor:
    return torch.arange(64).repeat_interleave(num_per_row)


def _xy(az_deg: list[float], r: float = 10.0) -> torch.Tensor:
    a = torch.deg2rad(torch.tensor(az_deg, dtype=torch.float64))
    return torch.stack([r * torch.cos(a), r * torch.sin(a)], 1)


# --- order -------------------------------------------------------------------------------------


def test_order_on_a_synthetic_scan_is_exact():
    pts = synthetic_scan()
    assert torch.equal(layers_from_order(pts), expected_rows())
    assert rows_are_plausible(pts, layers_from_order(pts), 64)


def test_order_rows_split_where_the_azimuth_wraps():
    # Two rows of 4 points: 10, 100, 200, 300 deg then 5, 90, 180, 350 deg.
    xy = _xy([10, 100, 200, 300, 5, 90, 180, 350])
    assert layers_from_order(xy).tolist() == [0, 0, 0, 0, 1, 1, 1, 1]


def test_tiny_back_steps_do_not_start_a_row():
    # Jitter inside a row (200 -> 199.99) and around the seam: 359.99 -> 0.01 -> 359.995 -> 0.02
    # starts ONE row (a naive "drop below -pi" rule would count two).
    xy = _xy([10, 100, 200, 199.99, 300, 359.99, 0.01, 359.995, 0.02, 100, 250])
    layer = layers_from_order(xy)
    assert layer.tolist() == [0, 0, 0, 0, 0, 0, 1, 0, 1, 1, 1]
    assert int(layer.max()) + 1 == 2


def test_negative_zero_ends_a_row_positive_zero_starts_one():
    # Real KITTI frames hold points exactly on the seam: y = -0.0 closes a row, y = +0.0 opens one.
    xy = torch.tensor([[10.0, 1.0], [-10.0, 0.5], [-10.0, -0.5], [10.0, -0.0], [10.0, 0.0], [-10.0, 1.0]])
    assert layers_from_order(xy).tolist() == [0, 0, 0, 0, 1, 1]


def test_empty_cloud():
    assert layers_from_order(torch.zeros(0, 4)).shape == (0,)
    assert layers_from_elevation(torch.zeros(0, 4), 64).shape == (0,)
    assert recover_layers(torch.zeros(0, 4), 64).shape == (0,)


# --- elevation ---------------------------------------------------------------------------------


def test_elevation_hand_made_table_with_heights():
    # Laser 0 at 0 deg sitting 0.2 m above the origin, laser 1 at -1 deg at the origin.
    table = torch.tensor([[0.0, 0.2], [-1.0, 0.0]])
    r = 2.0
    pts = torch.tensor([[r, 0, 0.2], [r, 0, r * math.tan(math.radians(-1))], [0, 50.0, 0.2], [50.0, 0, -0.5]])
    # 50 m, z = 0.2 -> laser 0 (0.23 deg); z = -0.5 at 50 m (-0.57 deg): nearer laser 1 (-1 deg) than 0 (0.23).
    assert layers_from_elevation(pts, 2, table).tolist() == [0, 1, 0, 1]
    # A table of elevations alone (deg): the point 0.2 m up at 2 m (5.7 deg) is still laser 0.
    assert layers_from_elevation(pts, 2, torch.tensor([0.0, -1.0])).tolist() == [0, 1, 0, 1]


def test_elevation_recovers_a_shuffled_synthetic_scan():
    pts = synthetic_scan()
    perm = torch.randperm(len(pts), generator=torch.Generator().manual_seed(1))
    assert torch.equal(layers_from_elevation(pts[perm], 64), expected_rows()[perm])


def test_default_table_is_the_hdl64e():
    t = torch.tensor(HDL64E_TABLE)
    assert t.shape == (64, 2)
    assert (t[1:, 0] < t[:-1, 0]).all()
    assert 1.5 < t[0, 0] < 2.5 and -25.5 < t[-1, 0] < -24.5  # specified field of view +2 .. -24.9 deg
    upper, lower = t[:32], t[32:]
    assert upper[-1, 0] > -8.9 and lower[0, 0] < -8.8  # two blocks of 32 lasers
    assert (upper[:, 1] > 0.19).all() and (lower[:, 1] < 0.13).all()  # upper block sits higher


def test_bad_tables_are_refused():
    pts = synthetic_scan(8)
    with pytest.raises(ValueError, match="no default elevation table for 32"):
        layers_from_elevation(pts, 32)
    with pytest.raises(ValueError, match="shape"):
        layers_from_elevation(pts, 3, torch.tensor([1.0, 0.0]))
    with pytest.raises(ValueError, match="top first"):
        layers_from_elevation(pts, 2, torch.tensor([-1.0, 1.0]))


# --- recover_layers ----------------------------------------------------------------------------


def test_auto_uses_order_then_elevation():
    pts = synthetic_scan()
    assert torch.equal(recover_layers(pts, 64), expected_rows())
    perm = torch.randperm(len(pts), generator=torch.Generator().manual_seed(2))
    assert not rows_are_plausible(pts[perm], layers_from_order(pts[perm]), 64)
    assert torch.equal(recover_layers(pts[perm], 64, "auto"), expected_rows()[perm])
    assert torch.equal(recover_layers(pts[perm], 64, "elevation"), expected_rows()[perm])


def test_order_method_refuses_a_shuffled_cloud():
    pts = synthetic_scan()
    perm = torch.randperm(len(pts), generator=torch.Generator().manual_seed(3))
    with pytest.raises(DataError, match="not 64 laser rows"):
        recover_layers(pts[perm], 64, "order")
    with pytest.raises(ValueError, match="layer method"):
        recover_layers(pts, 64, "ring")


def test_rows_must_go_top_first():
    pts = synthetic_scan()
    flipped = 63 - expected_rows()
    assert not rows_are_plausible(pts, flipped, 64)
    assert not rows_are_plausible(pts, expected_rows(), 65)  # wrong count


# --- every real KITTI frame --------------------------------------------------------------------
# Full 360-degree scans and camera-view crops (OpenPCDet's velodyne_reduced) alike, told apart per
# frame by ``factories.is_full_scan``. A crop keeps the scan order but only the camera's ~82 degrees
# of each row, so the order rows break there (``layers_from_order`` gives 0 and -1) and ragno
# recovers the rows from elevation; that this agrees with the full scan's rows point for point is
# checked on crops made from the full scans (test_kitti.py).


def real_scans(kitti_root: Path) -> list[Path]:
    scans = sorted(kitti_root.glob("*/velodyne/*.bin"))
    assert scans, f"no velodyne scans under {kitti_root}"
    return scans


def real_full_scans(kitti_root: Path) -> list[Path]:
    """The full 360-degree scans among ``real_scans``; skips the test when there is none."""
    full = [p for p in real_scans(kitti_root) if is_full_scan(load_scan(p))]
    if not full:
        pytest.skip(f"no full 360-degree scan under {kitti_root} (camera-view crops only): no scan-order rows to compare with")
    return full


def test_every_real_frame_has_64_rows_in_order(kitti_root):
    """A full scan: 64 plausible rows in scan order, which auto keeps. A camera-view crop: its order
    gives no 64 plausible rows, so auto falls back to elevation, whose rows are plausible for a crop
    (``factories.laser_rows_error``)."""
    for path in real_scans(kitti_root):
        pts = load_scan(path)
        layer = layers_from_order(pts)
        auto = recover_layers(pts, 64, "auto")
        if is_full_scan(pts):
            assert int(layer.max()) + 1 == 64, path
            assert rows_are_plausible(pts, layer, 64), path
            assert torch.equal(auto, layer), path
        else:
            assert not rows_are_plausible(pts, layer, 64), path
            assert torch.equal(auto, layers_from_elevation(pts, 64)), path
        assert laser_rows_error(pts, auto) is None, (path, laser_rows_error(pts, auto))


def test_default_table_fits_every_real_frame(kitti_root):
    """Per row, the median gap between a point's elevation and the table's model at its range.

    Rows: scan order on a full scan; on a crop, ragno's rows (elevation: each point on its nearest
    modelled laser, so a gap of up to half the 0.25-0.6 deg between lasers, ~0.15 deg, on its own):
    a median below 0.02 deg still says that the points lie on the modelled lasers. Rows of fewer than 20
    points are left out: the table is the HDL-64E's own (one sensor for all of KITTI), but the median of a
    handful of points in a narrow crop says nothing about it."""
    tan_e = torch.tan(torch.deg2rad(torch.tensor(HDL64E_TABLE, dtype=torch.float64)[:, 0]))
    height = torch.tensor(HDL64E_TABLE, dtype=torch.float64)[:, 1]
    for path in real_scans(kitti_root):
        pts = load_scan(path)
        layer = layers_from_order(pts) if is_full_scan(pts) else recover_layers(pts, 64)
        assert laser_rows_error(pts, layer) is None, (path, laser_rows_error(pts, layer))
        r = torch.hypot(pts[:, 0].double(), pts[:, 1].double())
        model = torch.atan2(r * tan_e[layer] + height[layer], r)
        gap = torch.rad2deg(elevation(pts) - model).abs()
        # Median per non-empty row: sort by (row, gap), take the middle element of each row.
        order = torch.argsort(layer.double() * 1e3 + gap)
        count = torch.bincount(layer, minlength=64)
        start = torch.cumsum(count, 0) - count
        rows = count >= 20
        assert bool(rows.any()), (path, count)
        per_row = gap[order][(start + (count - 1) // 2)[rows]]
        assert float(per_row.max()) < 0.02, (path, per_row.max())  # measured <= 0.005 deg


def test_elevation_agrees_with_order_on_shuffled_real_frames(kitti_root):
    # Full scans only (the reference is their scan order; crops: test_kitti.py builds them from
    # full scans). Measured: 100 % of points on each of the six sample frames, also with a table
    # fitted on three frames and checked on the other three (the model's residual is ~0.002 deg
    # against >= 0.25 deg between neighbouring lasers). 99.9 % leaves room for frames from other drives.
    for path in real_full_scans(kitti_root):
        pts = load_scan(path)
        layer = layers_from_order(pts)
        perm = torch.randperm(len(pts), generator=torch.Generator().manual_seed(0))
        agree = (layers_from_elevation(pts[perm], 64) == layer[perm]).double().mean()
        assert float(agree) >= 0.999, (path, float(agree))
        assert not rows_are_plausible(pts[perm], layers_from_order(pts[perm]), 64)  # so auto falls back

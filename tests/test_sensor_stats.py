"""ragno.data.sensor_stats on constructed inputs with known answers, and on every real nuScenes
frame found under $RAGNO_REAL_DATA/nuscenes."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from ragno.data import sensor_stats as ss
from ragno.data.io import read_point_file
from ragno.data.nuscenes import NUM_LAYERS, NuScenesReader
from ragno.structures import IGNORE, Boxes


def rotated(local: torch.Tensor, center: tuple[float, float, float], yaw: float) -> torch.Tensor:
    """Points given in a box's own frame (Tensor[N, 3]) moved to its centre and heading."""
    c, s = math.cos(yaw), math.sin(yaw)
    R = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    return local.to(torch.float64) @ R.T + torch.tensor(center, dtype=torch.float64)


def ring_scan(elevations_deg: list[float], step_deg: float, rng: torch.Generator, heights: list[float] | None = None,
              ranges: tuple[float, float] = (4.0, 40.0)) -> tuple[torch.Tensor, torch.Tensor]:
    """A full revolution: one return per firing of each ring at a random range, lasers at ``heights`` above the origin."""
    L, C = len(elevations_deg), int(round(360.0 / step_deg))
    az = (torch.arange(C, dtype=torch.float64) + 0.5) * math.radians(step_deg)
    r = ranges[0] + (ranges[1] - ranges[0]) * torch.rand(L, C, generator=rng, dtype=torch.float64)
    e = torch.deg2rad(torch.tensor(elevations_deg, dtype=torch.float64))[:, None]
    h = torch.zeros(L, 1, dtype=torch.float64) if heights is None else torch.tensor(heights, dtype=torch.float64)[:, None]
    xyz = torch.stack([r * torch.cos(az), r * torch.sin(az), r * torch.tan(e) + h], dim=-1).reshape(-1, 3)
    return xyz, torch.arange(L).repeat_interleave(C)


# ----------------------------------------------------------------------------- objects


def test_box_point_counts_counts_the_points_inside_a_rotated_box():
    yaw, centre = math.radians(30.0), (12.0, -3.0, -0.9)
    # 4 x 3 x 2 = 24 points strictly inside a 4.0 x 1.8 x 1.5 box ...
    g = torch.stack(torch.meshgrid(torch.linspace(-1.8, 1.8, 4), torch.linspace(-0.8, 0.8, 3), torch.tensor([-0.6, 0.6]),
                                   indexing="ij"), -1).reshape(-1, 3)
    # ... and 6 just outside each face (10 cm beyond it): inside the axis-aligned hull of the rotated box, some of them
    out = torch.tensor([[2.1, 0, 0], [-2.1, 0, 0], [0, 1.0, 0], [0, -1.0, 0], [0, 0, 0.85], [0, 0, -0.85]])
    pts = torch.cat([rotated(g, centre, yaw), rotated(out, centre, yaw)]).float()
    pts = torch.cat([pts, torch.rand(len(pts), 1)], dim=1)
    boxes = Boxes.create(torch.tensor([centre, (30.0, 5.0, -1.0)]), torch.tensor([[4.0, 1.8, 1.5], [4.0, 1.8, 1.5]]),
                         torch.tensor([yaw, 0.0]), torch.tensor([0, 0]))
    assert ss.box_point_counts(pts, boxes).tolist() == [24, 0]
    inside = ss.inside_any_box(pts, boxes)
    assert inside[:24].all() and not inside[24:].any()


def test_points_per_object_bins_by_class_and_range():
    counts = torch.tensor([0, 10, 20, 30, 40, 5, 7, 100, 3])
    label = torch.tensor([0, 0, 0, 0, 0, 1, 1, 0, IGNORE])
    dist = torch.tensor([25.0, 21.0, 29.9, 22.0, 28.0, 15.0, 45.0, 55.0, 25.0])
    table = ss.points_per_object(counts, label, dist)
    car = table["Car"]["20-30"]
    assert (car.n, car.zero_share, car.median, car.q25, car.q75) == (5, 0.2, 20.0, 10.0, 30.0)
    assert car.mean == pytest.approx(20.0)
    assert table["Car"]["all"].n == 5  # the car at 55 m is beyond the last bin; the IGNORE box is no car
    assert table["Pedestrian"]["10-20"].median == 5.0 and table["Pedestrian"]["40-50"].median == 7.0
    assert table["Cyclist"]["all"].n == 0 and math.isnan(table["Cyclist"]["all"].median)


def test_object_sizes_by_class():
    size = torch.tensor([[4.0, 1.6, 1.5], [5.0, 2.0, 1.7], [0.8, 0.6, 1.8]])
    s = ss.object_sizes(size, torch.tensor([0, 0, 1]), torch.tensor([10.0, 30.0, 5.0]))
    assert s["Car"].n == 2 and s["Car"].mean_lwh == pytest.approx((4.5, 1.8, 1.6))
    assert s["Car"].std_lwh == pytest.approx((0.5, 0.2, 0.1))
    assert s["Car"].distance_q25_median_q75 == pytest.approx((15.0, 20.0, 25.0))
    assert s["Pedestrian"].mean_lwh == pytest.approx((0.8, 0.6, 1.8)) and s["Cyclist"].n == 0


def test_unique_boxes_drops_the_same_object_seen_twice():
    c = torch.tensor([[10.0, 2.0, -1.0], [20.0, 0.0, -1.0], [10.001, 2.0, -1.0], [10.0, 2.0, -1.0]])
    boxes = Boxes.create(c, torch.ones(4, 3), torch.zeros(4), torch.tensor([0, 1, 0, IGNORE]))
    u = ss.unique_boxes(boxes)
    assert len(u) == 3 and u.label.tolist() == [0, 1, IGNORE]  # first occurrence kept, in the original order


# ----------------------------------------------------------------------------- rings


def test_grouped_quantile_matches_torch_quantile():
    rng = torch.Generator().manual_seed(0)
    v, g = torch.randn(500, generator=rng), torch.randint(0, 4, (500,), generator=rng)
    got = ss.grouped_quantile(v, g, 5, [0.05, 0.5, 0.9])
    for k in range(4):
        want = torch.quantile(v[g == k].double(), torch.tensor([0.05, 0.5, 0.9], dtype=torch.float64))
        assert torch.allclose(got[k], want)
    assert torch.isnan(got[4]).all()


def test_ring_profile_recovers_elevations_heights_and_step():
    rng = torch.Generator().manual_seed(1)
    el = [10.67, 2.0, -8.5, -30.67]
    xyz, ring = ring_scan(el, 0.4, rng, heights=[0.2, 0.2, 0.12, 0.0])
    prof = ss.ring_profile(xyz, ring, 4)
    assert prof.count.tolist() == [900] * 4
    assert prof.fit_elevation_deg == pytest.approx(el, abs=1e-6)
    assert prof.fit_height == pytest.approx([0.2, 0.2, 0.12, 0.0], abs=1e-6)
    # seen from the origin, a laser above it looks higher than it points, the nearer the more
    assert (prof.elevation_deg[:3] > torch.tensor(el[:3], dtype=torch.float64)).all()
    assert float(prof.elevation_deg[3]) == pytest.approx(-30.67, abs=1e-9)
    assert prof.step_deg == pytest.approx([0.4] * 4, abs=1e-9) and prof.all_step_deg == pytest.approx(0.4)


def test_sideways_selects_the_returns_square_to_travel_for_the_elevation():
    rng = torch.Generator().manual_seed(4)
    xyz, ring = ring_scan([-10.0, -20.0], 1.0, rng, ranges=(4.0, 12.0))
    # travel along +y: ahead and behind (two thirds of the points), moved 0.3 m towards the sensor along y, as a
    # motion compensation moves them along the travel direction (here nearer on both sides, so the median moves)
    side = ss.sideways(xyz, (0.0, 1.0))
    az = torch.rad2deg(torch.atan2(xyz[:, 1], xyz[:, 0])).remainder(180.0)  # 0 / 180 = square to +y
    assert torch.equal(side, (az <= 30.0) | (az >= 150.0))
    moved = xyz.clone()
    moved[~side, 1] -= 0.3 * torch.sign(moved[~side, 1])
    biased = ss.ring_profile(moved, ring, 2)
    prof = ss.ring_profile(moved, ring, 2, elevation_mask=side)
    assert prof.elevation_deg == pytest.approx([-10.0, -20.0], abs=1e-9)
    assert (biased.elevation_deg - torch.tensor([-10.0, -20.0], dtype=torch.float64)).abs().max() > 0.05


def test_no_return_share_of_a_scan_with_known_gaps():
    rng = torch.Generator().manual_seed(2)
    step = 0.2
    xyz, ring = ring_scan([-5.0, -10.0, -15.0], step, rng)  # 1800 firings per ring
    col = torch.arange(len(ring)) % 1800
    # ring 0: a 90-degree sector lost (450 firings); ring 1: every 10th firing lost; ring 2: all there
    keep = ~(((ring == 0) & (col >= 300) & (col < 750)) | ((ring == 1) & (col % 10 == 0)))
    az = torch.atan2(xyz[:, 1], xyz[:, 0])
    # phase 0.37 step off the bins' natural centres and jitter of +-0.3 step: still one return per bin
    az = az + math.radians(step) * (0.37 + 0.6 * (torch.rand(len(az), generator=rng, dtype=torch.float64) - 0.5))
    r = torch.hypot(xyz[:, 0], xyz[:, 1])
    moved = torch.stack([r * torch.cos(az), r * torch.sin(az), xyz[:, 2]], dim=1)
    share = ss.no_return_share(moved[keep], ring[keep], 3, step)
    assert share.tolist() == pytest.approx([0.25, 0.1, 0.0], abs=1e-12)
    assert ss.no_return_share(moved[ring == 2], ring[ring == 2], 3, step).tolist() == [1.0, 1.0, 0.0]


def test_classify_returns():
    pts = torch.tensor([[0.0, -0.3, -0.01], [0.2, 0.1, 0.0], [0.3, 0.2, -0.4], [1.5, 0.0, -0.9], [0.9, 0.0, 0.0],
                        [3.0, 0.0, -1.8], [20.0, 5.0, 1.0]])
    assert ss.classify_returns(pts).tolist() == [ss.NO_RETURN, ss.NO_RETURN, ss.NEAR, ss.NEAR, ss.NO_RETURN, ss.SCENE, ss.SCENE]


# ----------------------------------------------------------------------------- ground, clutter, intensity


def test_local_ground_follows_a_slope_under_a_wall():
    rng = torch.Generator().manual_seed(3)
    xy = torch.rand(20000, 2, generator=rng, dtype=torch.float64) * torch.tensor([40.0, 20.0]) - torch.tensor([0.0, 10.0])
    ground = -1.8 + 0.02 * xy[:, 0]
    z = ground + 0.01 * torch.randn(len(xy), generator=rng, dtype=torch.float64)
    # a wall 0.5-3 m above the ground covering the 2 m cells of x in [20, 22), every y: no ground point there
    wall = (xy[:, 0] >= 20) & (xy[:, 0] < 22)
    z = torch.where(wall, ground + 0.5 + 2.5 * torch.rand(len(xy), generator=rng, dtype=torch.float64), z)
    pts = torch.cat([xy, z[:, None]], dim=1)
    est = ss.local_ground(pts)
    assert not torch.isnan(est).any()
    # the 3 x 3 cells span 6 m: at most 6 m x slope 0.02 lower than the truth, plus 4 sigma of noise
    tol = 6 * 0.02 + 4 * 0.01
    err = est - ground
    assert err[~wall].abs().max() < tol
    assert err[wall].abs().max() < tol  # the wall's cells take their neighbours' ground
    assert err.median() < 0 and err.median() > -tol  # a low quantile, then the lowest neighbour: below the truth
    h = pts[:, 2] - est
    assert (h[wall] > 0.5 - tol).all() and (h[~wall].abs() < tol).all()


def test_binned_counts():
    h = torch.tensor([0.0, 0.1, 0.5, 1.5, 3.0, 5.0, -1.0, float("nan"), 0.0])
    d = torch.tensor([5.0, 15.0, 15.0, 25.0, 35.0, 45.0, 5.0, 5.0, 60.0])
    m = ss.binned_counts(h, d)
    assert m.shape == (6, 5) and int(m.sum()) == 7
    assert m[1].tolist() == [1, 1, 0, 0, 0] and m[2, 1] == 1 and m[3, 2] == 1 and m[4, 3] == 1 and m[5, 4] == 1 and m[0, 0] == 1


def test_intensity_summary():
    v = torch.arange(101, dtype=torch.float64) / 100.0
    s = ss.intensity_summary(v, bins=10)
    assert s.n == 101 and s.mean == pytest.approx(0.5)
    assert s.quantiles == pytest.approx((0.05, 0.25, 0.5, 0.75, 0.95))
    assert sum(s.hist) == pytest.approx(1.0) and s.hist[-1] == pytest.approx(11 / 101)  # 0.9 .. 1.0 inclusive
    assert ss.intensity_summary(torch.zeros(0)).n == 0


# ----------------------------------------------------------------------------- images


def test_image_stats_on_known_images():
    red = torch.zeros(8, 10, 3, dtype=torch.uint8)
    red[..., 0] = 255
    s = ss.image_stats(red)
    assert s.mean_rgb == pytest.approx((1.0, 0.0, 0.0)) and s.std_rgb == pytest.approx((0.0, 0.0, 0.0), abs=1e-6)
    assert s.saturation == pytest.approx(1.0) and s.rms_contrast == pytest.approx(0.0, abs=1e-6) and s.gradient == 0.0
    # vertical stripes black / white, one pixel wide: luma 0 / 1, every horizontal step 1
    stripes = torch.zeros(6, 8, 3, dtype=torch.uint8)
    stripes[:, 1::2] = 255
    s = ss.image_stats(stripes)
    assert s.rms_contrast == pytest.approx(0.5, abs=1e-6) and s.gradient == pytest.approx(1.0, abs=1e-6)
    assert s.saturation == 0.0 and (s.height, s.width) == (6, 8)


# ----------------------------------------------------------------------------- real data


@pytest.mark.real_data
def test_real_nuscenes_ring_elevations_are_ordered_and_span_a_32_ring_sensor(nuscenes_root: Path):
    versions = sorted(p.name for p in nuscenes_root.glob("v1.0-*") if p.is_dir())
    assert versions, f"no v1.0-* table folder under {nuscenes_root}"
    files = NuScenesReader(nuscenes_root, version=versions[0]).lidar_files()
    assert files
    for _, path in files:
        raw, _ = read_point_file(path, 5)
        kind = ss.classify_returns(raw[:, :3])
        scene = kind == ss.SCENE
        ring = (NUM_LAYERS - 1) - raw[scene, 4].long()  # the file counts from the lowest laser
        prof = ss.ring_profile(raw[scene, :3], ring, NUM_LAYERS)
        el = prof.elevation_deg
        assert not torch.isnan(el).any(), f"{path}: a ring without returns"
        assert (el[1:] < el[:-1]).all(), f"{path}: elevations not strictly decreasing from the top laser: {el.tolist()}"
        assert 8.0 < float(el[0]) < 13.0 and -33.0 < float(el[-1]) < -28.0, f"{path}: span {float(el[0])} .. {float(el[-1])}"
        gaps = el[:-1] - el[1:]
        assert (gaps > 1.0).all() and (gaps < 1.7).all(), f"{path}: ring spacing {gaps.tolist()}"
        assert 0.25 < prof.all_step_deg < 0.45

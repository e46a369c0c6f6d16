"""Simulated rotating LiDAR: scan order (layer recovery), points on the surfaces, first hit only, culling,
noise / dropout statistics, presets and configurable elevation tables."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from ragno.data.layers import layers_from_elevation, layers_from_order, rows_are_plausible
from ragno.data.synthetic import SimConfig
from ragno.data.synthetic.frame import frame_rng
from ragno.data.synthetic.lidar import PRESETS, cast_lidar, lidar_rects, make_sensor, ray_grid, scan
from ragno.data.synthetic.materials import M
from ragno.data.synthetic.raycast import BOX, GROUND, cast, rects_from_bounds
from ragno.data.synthetic.scene import make_scene
from ragno.errors import ConfigError


def _scene(sensor_name: str = "hdl64", seed: int = 0, index: int = 0, **kw):
    cfg = SimConfig(seed=seed, sensor=sensor_name, **kw)
    sensor = make_sensor(cfg)
    return make_scene(cfg, sensor, frame_rng(seed, index)), sensor


def _surface_distance(scene, lidar_scan) -> np.ndarray:
    """|distance| of each (noise-free) point to the surface of the primitive (or ground) it hit, ndarray[P] (m)."""
    p = lidar_scan.points[:, :3].astype(np.float64)
    # Use the exact float64 hit: origin + t * d (the float32 storage alone is ~1e-6 relative).
    out = np.full(len(p), np.inf)
    prims, ground = scene.prims, scene.ground
    hit_prim = lidar_scan.prim
    g = hit_prim == GROUND
    mat = lidar_scan.material
    flat = g & (mat != M["kerb"])
    out[flat] = np.abs(p[flat, 2] - ground.height(p[flat, 0], p[flat, 1]))
    kerb = g & (mat == M["kerb"])
    lat = ground.lateral(p[kerb, 0], p[kerb, 1])
    out[kerb] = np.minimum(np.abs(lat - ground.road_min), np.abs(lat - ground.road_max))
    for q in np.unique(hit_prim[hit_prim >= 0]):
        sel = hit_prim == q
        rel = p[sel] - prims.center[q]
        if prims.kind[q] == BOX:
            c, s = math.cos(prims.yaw[q]), math.sin(prims.yaw[q])
            local = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]], axis=1)
            # Signed distance to a box: outside part, or (inside) the nearest face.
            q_ = np.abs(local) - prims.half[q]
            outside = np.linalg.norm(np.maximum(q_, 0), axis=1)
            inside = np.minimum(q_.max(axis=1), 0)
            out[sel] = np.abs(outside + inside)
        else:
            radial = np.hypot(rel[:, 0], rel[:, 1]) - prims.half[q, 0]
            vertical = np.abs(rel[:, 2]) - prims.half[q, 2]
            dq = np.stack([radial, vertical], axis=1)
            out[sel] = np.abs(np.linalg.norm(np.maximum(dq, 0), axis=1) + np.minimum(dq.max(axis=1), 0))
    return out


@pytest.mark.parametrize("name,layers", [("hdl64", 64), ("hdl32", 32), ("vlp16", 16)])
def test_layers_from_order_finds_exactly_the_simulated_layers(name, layers):
    for index in range(2):
        scene, sensor = _scene(name, seed=3, index=index)
        s = scan(scene, sensor, frame_rng(3, index, "lidar"))
        pts = torch.from_numpy(s.points)
        rows = layers_from_order(pts)
        assert int(rows.max()) + 1 == layers == sensor.num_layers
        assert torch.equal(rows, torch.from_numpy(s.ring))
        assert rows_are_plausible(pts, rows, layers)
        # Row order: top laser first, each row counter-clockwise from azimuth 0.
        assert np.all(np.diff(s.ring) >= 0)
        az = np.mod(np.arctan2(s.points[:, 1], s.points[:, 0]), 2 * np.pi)
        same_row = np.diff(s.ring) == 0
        assert np.all(np.diff(az)[same_row] > 0)
    # The HDL-64 lasers sit above the origin like the real sensor's (the fitted table): the elevation
    # model of the data pipeline recovers the rows too, also from a shuffled cloud.
    if name == "hdl64":
        perm = torch.randperm(len(pts), generator=torch.Generator().manual_seed(0))
        assert torch.equal(layers_from_elevation(pts[perm], 64), rows[perm])


def test_preset_tables():
    assert PRESETS["hdl64"].num_layers == 64 and PRESETS["hdl64"].mount_height == 1.73
    assert PRESETS["hdl64"].elevations_deg[0] == pytest.approx(2.0, abs=0.1)
    assert PRESETS["hdl64"].elevations_deg[-1] == pytest.approx(-24.9, abs=0.2)
    assert PRESETS["hdl64"].azimuth_res_deg == pytest.approx(0.17, abs=0.01)
    h32 = PRESETS["hdl32"]
    assert (h32.num_layers, h32.mount_height) == (32, 1.84)
    # the elevations measured on nuScenes' scans: within 0.11 deg of the data sheet's even spread, strictly decreasing
    assert h32.elevations_deg == pytest.approx(tuple(np.linspace(10.67, -30.67, 32)), abs=0.11)
    assert all(a > b for a, b in zip(h32.elevations_deg, h32.elevations_deg[1:]))
    assert PRESETS["vlp16"].num_layers == 16


def test_points_lie_on_the_surfaces_they_hit():
    scene, sensor = _scene(range_noise=0.0, dropout=0.0)
    s = scan(scene, sensor, frame_rng(0, 0, "lidar"))
    # float32 storage of x, y, z at up to 120 m costs < 1e-5 m; the geometry itself must be far below 1e-3.
    dist = _surface_distance(scene, s)
    assert np.isfinite(dist).all()
    assert dist.max() < 1e-3, dist.max()
    assert (s.point_instance >= 0).sum() > 500  # objects are hit
    assert set(np.unique(s.material)) >= {M["asphalt"], M["sidewalk"], M["facade"], M["paint"]}


def test_first_hit_only_nothing_between_sensor_and_point():
    scene, sensor = _scene(range_noise=0.0, dropout=0.0)
    s = scan(scene, sensor, frame_rng(0, 0, "lidar"))
    rng = np.random.default_rng(0)
    on_objects = np.flatnonzero(s.point_instance >= 0)
    pick = np.concatenate([rng.choice(on_objects, 1500, replace=False), rng.choice(len(s.points), 1000, replace=False)])
    origin = np.zeros((len(pick), 3))
    origin[:, 2] = np.asarray(sensor.laser_heights)[s.ring[pick]]
    end = s.points[pick, :3].astype(np.float64)
    frac = np.linspace(0.02, 0.995, 25)
    samples = origin[:, None] + frac[None, :, None] * (end - origin)[:, None]  # (K, S, 3)
    flat = samples.reshape(-1, 3)
    prims = scene.prims
    inside = np.zeros(len(flat), dtype=bool)
    radius = np.linalg.norm(prims.half, axis=1)
    for q in range(len(prims)):
        rel = flat - prims.center[q]
        near = np.abs(rel).max(axis=1) < radius[q]
        rel = rel[near]
        if prims.kind[q] == BOX:
            c, s_ = math.cos(prims.yaw[q]), math.sin(prims.yaw[q])
            lx, ly = c * rel[:, 0] + s_ * rel[:, 1], -s_ * rel[:, 0] + c * rel[:, 1]
            inside[near] |= (np.abs(lx) < prims.half[q, 0]) & (np.abs(ly) < prims.half[q, 1]) & (np.abs(rel[:, 2]) < prims.half[q, 2])
        else:
            inside[near] |= (np.hypot(rel[:, 0], rel[:, 1]) < prims.half[q, 0]) & (np.abs(rel[:, 2]) < prims.half[q, 2])
    assert not inside.any(), f"{inside.sum()} samples inside a primitive before the hit"
    below = flat[:, 2] < scene.ground.height(flat[:, 0], flat[:, 1]) - 1e-6
    assert not below.any(), f"{below.sum()} samples under the ground before the hit"


def test_culling_loses_no_hit():
    """The angular-bounds rectangles give exactly the hits of testing every primitive on every ray."""
    scene, sensor = _scene()
    sensor = replace(sensor, azimuth_res_deg=1.0)
    grid, el, az = ray_grid(sensor)
    culled = cast(grid, scene.prims, scene.ground, lidar_rects(scene, sensor, el, az.size), sensor.max_range)
    q = len(scene.prims)
    every = rects_from_bounds(np.zeros(q, int), np.full(q, el.size - 1), np.zeros(q, int), np.full(q, az.size - 1),
                              grid.shape, wrap=True)
    full = cast(grid, scene.prims, scene.ground, every, sensor.max_range)
    assert np.array_equal(culled.prim, full.prim)
    np.testing.assert_array_equal(culled.t, full.t)
    assert (culled.prim >= 0).sum() > 1000


def test_rects_wrap_round_the_seam():
    r = rects_from_bounds(np.array([0]), np.array([1]), np.array([-2]), np.array([1]), (3, 10), wrap=True)
    assert r.tolist() == [[0, 0, 2, 8, 10], [0, 0, 2, 0, 2]]
    r = rects_from_bounds(np.array([0, 2]), np.array([5, 1]), np.array([3, 0]), np.array([20, 4]), (4, 10), wrap=False)
    assert r.tolist() == [[0, 0, 4, 3, 10]]  # clipped; the empty one dropped


def test_noise_dropout_and_range_limits():
    scene, sensor = _scene()
    hits, _ = cast_lidar(scene, sensor)
    s = scan(scene, sensor, frame_rng(0, 0, "lidar"))
    returns = (np.isfinite(hits.t) & (hits.t >= sensor.min_range)).sum()
    assert len(s.points) / returns == pytest.approx(1 - sensor.dropout, abs=0.005)
    origin = np.zeros((len(s.points), 3))
    origin[:, 2] = np.asarray(sensor.laser_heights)[s.ring]
    measured = np.linalg.norm(s.points[:, :3] - origin, axis=1)
    err = measured - s.distance
    assert abs(err.mean()) < 1e-3
    assert err.std() == pytest.approx(sensor.range_noise, rel=0.05)
    assert s.distance.min() >= sensor.min_range and s.distance.max() <= sensor.max_range
    assert s.points[:, 3].min() >= 0 and s.points[:, 3].max() <= 1
    # Retro-reflective lane markings return more than asphalt.
    i = s.points[:, 3]
    assert i[s.material == M["marking"]].mean() > 2 * i[s.material == M["asphalt"]].mean()


def test_custom_elevation_table_and_sky_rows():
    table = tuple(np.linspace(3.0, -20.0, 24))
    scene, sensor = _scene(elevations_deg=table, azimuth_res_deg=0.4)
    assert sensor.num_layers == 24 and sensor.name == "custom"
    s = scan(scene, sensor, frame_rng(0, 0, "lidar"))
    assert int(layers_from_order(torch.from_numpy(s.points)).max()) + 1 == 24
    el = np.degrees(np.arctan2(s.points[:, 2], np.hypot(s.points[:, 0], s.points[:, 1])))
    np.testing.assert_allclose(el[s.ring == 0].mean(), 3.0, atol=0.3)
    # A laser pointing almost straight up sees nothing: the scan refuses rather than lose a row.
    scene, sensor = _scene(elevations_deg=(85.0, 0.0, -10.0), azimuth_res_deg=2.0)
    with pytest.raises(ConfigError, match="laser rows \\[0\\]"):
        scan(scene, sensor, frame_rng(0, 0, "lidar"))


def test_object_return_thins_objects_with_range_and_leaves_the_ground():
    """SimConfig.object_return: rays on objects return with probability q exp(-r / falloff); ground rays keep
    their returns (the dropout draws come first, so the same ground rays return)."""
    scene, sensor = _scene("hdl32", seed=3)
    plain = scan(scene, sensor, frame_rng(3, 0, "lidar"))
    thin = scan(scene, sensor, frame_rng(3, 0, "lidar"), object_return=(0.0, 20.0))
    assert (plain.point_instance < 0).sum() == (thin.point_instance < 0).sum()
    on_plain, on_thin = plain.point_instance >= 0, thin.point_instance >= 0
    assert 0 < on_thin.sum() < on_plain.sum()
    # kept share by range: about U(0.5, 1) x exp(-r / 20) (mean 0.75 exp(-r / 20)), falling with range
    r_plain, r_thin = plain.distance[on_plain], thin.distance[on_thin]
    shares = []
    for lo, hi in ((3, 12), (12, 25), (25, 50)):
        n_plain = ((r_plain >= lo) & (r_plain < hi)).sum()
        if n_plain > 40:
            share = ((r_thin >= lo) & (r_thin < hi)).sum() / n_plain
            expected = 0.75 * np.exp(-(lo + hi) / 2 / 20)
            assert share == pytest.approx(expected, rel=0.5), (lo, hi)
            shares.append(share)
    assert len(shares) >= 2 and all(a > b for a, b in zip(shares, shares[1:]))
    dark = scan(scene, sensor, frame_rng(3, 0, "lidar"), object_return=(1.0, 1e9))  # every object dark: q < 0.15
    assert (dark.point_instance >= 0).sum() < 0.15 * on_plain.sum()


def test_intensity_scale_multiplies_every_intensity():
    scene, sensor = _scene("hdl32", seed=4)
    a = scan(scene, sensor, frame_rng(4, 0, "lidar"))
    b = scan(scene, sensor, frame_rng(4, 0, "lidar"), intensity_scale=0.25)
    assert np.array_equal(a.points[:, :3], b.points[:, :3])
    unclipped = (a.points[:, 3] > 0) & (a.points[:, 3] < 1)
    assert unclipped.mean() > 0.5
    assert np.allclose(b.points[unclipped, 3], 0.25 * a.points[unclipped, 3], atol=1e-6)
    assert b.points[:, 3].max() <= 0.25 + 1e-6


def test_nuscenes_object_sizes():
    from ragno.data.synthetic.objects import object_size

    rng = np.random.default_rng(0)
    cars = np.stack([object_size(rng, "Car", "nuscenes") for _ in range(3000)])
    kitti = np.stack([object_size(rng, "Car") for _ in range(3000)])
    assert cars.mean(0) == pytest.approx((4.61, 2.03, 1.70), abs=0.06)
    assert kitti.mean(0) == pytest.approx((3.88, 1.63, 1.53), abs=0.06)
    with pytest.raises(ConfigError, match="object_sizes"):
        SimConfig(object_sizes="waymo")
    with pytest.raises(ConfigError, match="object_return"):
        SimConfig(object_return=(1.5, 40.0))

"""Synthetic street scenes: determinism, config checks, placement (no overlap, 3-50 m, on road or sidewalk),
KITTI-like class proportions and sizes, and object parts inside their labelled boxes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ragno.data.synthetic import LABELLED_KINDS, SimConfig, simulate_frame
from ragno.data.synthetic.frame import frame_rng
from ragno.data.synthetic.lidar import make_sensor
from ragno.data.synthetic.objects import SIZE_STATS
from ragno.data.synthetic.raycast import BOX, CYLINDER
from ragno.data.synthetic.scene import EGO, FRONT_HALF_FOV, footprint, make_scene, overlaps
from ragno.errors import ConfigError

SMALL = dict(image_width=310, image_height=94)


def _scenes(n: int, seed: int = 0, **kw):
    cfg = SimConfig(seed=seed, **kw)
    sensor = make_sensor(cfg)
    return [make_scene(cfg, sensor, frame_rng(seed, i)) for i in range(n)]


def test_frames_are_deterministic_and_differ_by_index():
    cfg = SimConfig(seed=7, **SMALL)
    a, b, c = simulate_frame(cfg, 3), simulate_frame(cfg, 3), simulate_frame(cfg, 4)
    assert np.array_equal(a.points, b.points) and np.array_equal(a.ring, b.ring)
    assert np.array_equal(a.views[0].image, b.views[0].image)
    assert [o.center.tolist() for o in a.objects] == [o.center.tolist() for o in b.objects]
    assert [(lab.kind, lab.box2d.tolist(), lab.occlusion) for lab in a.labels[0]] == \
        [(lab.kind, lab.box2d.tolist(), lab.occlusion) for lab in b.labels[0]]
    assert (a.seed, a.index) == (7, 3)
    assert a.points.shape != c.points.shape or not np.array_equal(a.points, c.points)
    assert [o.center.tolist() for o in a.objects] != [o.center.tolist() for o in c.objects]
    assert not np.array_equal(simulate_frame(SimConfig(seed=8, **SMALL), 3).points[:100], a.points[:100])


def test_same_street_for_every_lidar():
    """The scene does not depend on the sensor: the same seed gives the same street, the ground at each
    sensor's mount height."""
    a = _scenes(1, sensor="hdl64")[0]
    b = _scenes(1, sensor="hdl32")[0]
    assert [o.kind for o in a.objects] == [o.kind for o in b.objects]
    for oa, ob in zip(a.objects, b.objects):
        np.testing.assert_allclose(oa.center[:2], ob.center[:2])
        assert oa.center[2] - ob.center[2] == pytest.approx(1.84 - 1.73)


def test_config_checks_and_fingerprint():
    for bad in (dict(sensor="hdl128"), dict(cameras="fisheye"), dict(image_width=4), dict(num_labelled=(5, 2)),
                dict(class_weights=(1.0, -1.0, 0.0)), dict(min_distance=60.0), dict(elevations_deg=(1.0, 2.0)),
                dict(front_fraction=1.5)):
        with pytest.raises(ConfigError):
            SimConfig(**bad)
    fp = SimConfig().fingerprint()
    assert fp == SimConfig().fingerprint() and len(fp) == 16
    assert len({fp, SimConfig(seed=1).fingerprint(), SimConfig(sensor="vlp16").fingerprint(),
                SimConfig(class_weights=(0.5, 0.3, 0.2)).fingerprint()}) == 4
    with pytest.raises(ConfigError):
        simulate_frame(SimConfig(), -1)
    shares = SimConfig().front_share, SimConfig(cameras="nuscenes").front_share, SimConfig(front_fraction=0.1).front_share
    assert shares == (0.7, 0.25, 0.1)


def test_overlap_test_on_hand_cases():
    a = footprint(np.zeros(3), np.array([4.0, 2.0]), 0.0)
    others = np.stack([
        footprint(np.array([4.5, 0.0, 0]), np.array([4.0, 2.0]), 0.0),  # 0.5 m gap along x
        footprint(np.array([3.9, 0.0, 0]), np.array([4.0, 2.0]), 0.0),  # touching within 0.1 m
        footprint(np.array([3.4, 3.4, 0]), np.array([4.0, 2.0]), math.pi / 4),  # rotated, 0.69 m from the corner (2, 1)
        footprint(np.array([2.8, 2.8, 0]), np.array([4.0, 2.0]), math.pi / 4),  # rotated, 0.09 m beyond x = 2
        footprint(np.array([2.0, 1.2, 0]), np.array([1.0, 1.0]), 0.3),  # overlaps the corner
    ])
    assert overlaps(a, others, 0.3).tolist() == [False, True, False, True, True]


def test_placement_no_overlap_range_and_ground():
    scenes = _scenes(25, seed=1)
    ego = footprint(np.array([EGO[0], EGO[1], 0.0]), np.array(EGO[2:]), 0.0)
    n_front = n_all = 0
    for scene in scenes:
        g = scene.ground
        feet = np.stack([footprint(o.center, o.size, o.yaw) for o in scene.objects])
        for i in range(len(feet)):
            assert not overlaps(feet[i], np.delete(feet, i, axis=0), 0.29).any()
        assert not overlaps(ego, feet, 0.29).any()
        for o, foot in zip(scene.objects, feet):
            r = math.hypot(o.center[0], o.center[1])
            assert 3.0 <= r <= 50.0
            n_front += abs(math.atan2(o.center[1], o.center[0])) <= FRONT_HALF_FOV
            n_all += 1
            # Wholly on the road or wholly on a sidewalk; standing on the surface (bottom at its lowest point).
            on_road = g.on_road(foot[:, 0], foot[:, 1])
            assert on_road.all() or not on_road.any()
            bottom = o.center[2] - o.size[2] / 2
            assert bottom == pytest.approx(g.height(foot[:, 0], foot[:, 1]).min(), abs=1e-9)
        # Parts stay inside the object's box (the label encloses the geometry).
        prims = scene.prims
        corners = prims.corners()
        for o in scene.objects:
            c, s = math.cos(o.yaw), math.sin(o.yaw)

            def to_local(p):
                p = p - o.center
                return np.stack([c * p[..., 0] + s * p[..., 1], -s * p[..., 0] + c * p[..., 1], p[..., 2]], -1)

            mine = prims.instance == o.instance
            box, cyl = mine & (prims.kind == BOX), mine & (prims.kind == CYLINDER)
            assert (np.abs(to_local(corners[box])) <= o.size / 2 + 1e-9).all(), o.kind
            centre = np.abs(to_local(prims.center[cyl]))  # a circle of radius r round the centre
            reach = centre + prims.half[cyl] * np.array([1.0, 1.0, 1.0])
            assert (reach <= o.size / 2 + 1e-9).all(), o.kind
    assert n_front / n_all >= 0.6


def test_class_proportions_and_sizes():
    cfg = SimConfig(seed=2)
    scenes = _scenes(80, seed=2)
    objects = [o for s in scenes for o in s.objects]
    labelled = [o for o in objects if o.labelled]
    assert all(o.kind in LABELLED_KINDS for o in labelled)
    assert {o.kind for o in objects if not o.labelled} == {"Pole", "Tree", "Bin", "Trailer", "Van-like"}
    share = {k: sum(o.kind == k for o in labelled) / len(labelled) for k in LABELLED_KINDS}
    assert share["Car"] > share["Pedestrian"] > share["Cyclist"] > 0.05
    for k, w in zip(LABELLED_KINDS, cfg.class_weights):
        assert share[k] == pytest.approx(w / sum(cfg.class_weights), abs=0.07), share
    assert len(labelled) / len(scenes) >= cfg.num_labelled[0]  # nearly every drawn object finds a spot
    for kind, (mean, std) in SIZE_STATS.items():
        sizes = np.array([o.size for o in labelled if o.kind == kind])
        np.testing.assert_allclose(sizes.mean(axis=0), mean, atol=0.12)
        np.testing.assert_allclose(sizes.std(axis=0), std, rtol=0.35)
    # Distractors of pedestrian-like footprint and height exist (poles, trunks).
    poles = [o for o in objects if o.kind == "Pole" and 1.5 < o.size[2] < 3.5]
    assert poles


def test_open_fraction_leaves_blocks_out_and_opens_the_far_ground():
    """open_fraction=0 is the closed street canyon of every earlier version (same scenes, same
    fingerprint); 1 leaves every block out; in between, fewer facades and more far ground returns."""
    from ragno.data.synthetic.materials import M

    def facades(scene) -> int:
        return int((scene.prims.material == M["facade"]).sum())

    closed, half, open_ = (_scenes(4, open_fraction=f) for f in (0.0, 0.5, 1.0))
    assert SimConfig(open_fraction=0.0).fingerprint() == SimConfig().fingerprint() != SimConfig(open_fraction=0.5).fingerprint()
    assert all(facades(s) >= 10 for s in closed) and all(facades(s) == 0 for s in open_)
    assert sum(map(facades, closed)) > 1.3 * sum(map(facades, half)) > 0
    # the objects are placed after the blocks: every scene with open ground still holds objects
    assert all(len(s.objects) > 0 for s in half)
    with pytest.raises(ConfigError, match="open_fraction"):
        SimConfig(open_fraction=1.5)

    def far_ground(**kw) -> int:  # returns 30-60 m away within 0.3 m of the ground
        cfg = SimConfig(seed=0, sensor="hdl32", cameras="nuscenes", surround_width=160, surround_height=90, **kw)
        n = 0
        for i in range(3):
            f = simulate_frame(cfg, i)
            r = np.hypot(f.points[:, 0], f.points[:, 1])
            n += int(((r > 30) & (r < 60) & (f.points[:, 2] < -1.84 + 0.3)).sum())
        return n

    assert far_ground(open_fraction=0.6) > 1.3 * far_ground()

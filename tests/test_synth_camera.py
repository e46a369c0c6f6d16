"""Simulated cameras and labels: calibration, projection bounds, depth, image/LiDAR agreement, truncation and
occlusion on hand-made scenes, per-class appearance."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ragno.data.synthetic import SimConfig, simulate_frame
from ragno.data.synthetic.camera import (
    KITTI_TR_VELO_TO_CAM,
    NUSCENES_RIG,
    kitti_camera,
    look_camera,
    make_cameras,
    projected_bounds,
    render,
)
from ragno.data.synthetic.records import SimObject
from ragno.data.synthetic.labels import box_corners, make_labels, occlusion_level, truncation
from ragno.data.synthetic.scene import Lighting, build_scene, flat_ground

LIGHT = Lighting(sun=(0.5, 0.3, 0.81), sun_strength=0.8, ambient=0.35, sky_top=(0.3, 0.5, 0.85),
                 sky_horizon=(0.75, 0.83, 0.92), exposure=1.0, tint=(1.0, 1.0, 1.0))
H = 1.73  # LiDAR height above the flat test ground (m)


def _obj(i: int, kind: str, x: float, y: float, size: tuple[float, float, float], yaw: float = 0.0) -> SimObject:
    return SimObject(kind=kind, center=np.array([x, y, -H + size[2] / 2]), size=np.array(size), yaw=yaw,
                     labelled=kind in ("Car", "Pedestrian", "Cyclist"), instance=i)


def _view(objects, camera=None, seed=0):
    scene = build_scene(tuple(objects), flat_ground(), np.random.default_rng(seed), LIGHT)
    view = render(scene, camera or kitti_camera(), np.random.default_rng(seed))
    return scene, view


def test_kitti_calibration():
    cam = kitti_camera()
    assert (cam.width, cam.height) == (1242, 375)
    np.testing.assert_allclose(cam.K, [[721.5377, 0, 609.5593], [0, 721.5377, 172.854], [0, 0, 1]])
    r = cam.lidar_to_cam[:3, :3]
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    centre = cam.cam_to_lidar[:3, 3]
    expected = -KITTI_TR_VELO_TO_CAM[:, :3].T @ KITTI_TR_VELO_TO_CAM[:, 3]  # about 0.27 m ahead, 0.08 m below
    np.testing.assert_allclose(centre, expected, atol=2e-3)
    assert centre[0] == pytest.approx(0.27, abs=0.01) and centre[2] == pytest.approx(-0.08, abs=0.01)
    # A point 20 m straight ahead lands near the principal point (KITTI's camera looks along x).
    uvw = cam.lidar_to_image @ np.array([20.0, 0.0, 0.0, 1.0])
    assert uvw[0] / uvw[2] == pytest.approx(609.6, abs=15) and uvw[1] / uvw[2] == pytest.approx(172.9 + 721.5 * 0.08 / 20, abs=15)
    small = kitti_camera(621, 188)
    assert small.K[0, 0] == pytest.approx(721.5377 / 2) and small.K[0, 2] == pytest.approx(609.5593 / 2)


def test_nuscenes_rig_covers_all_round():
    cams = make_cameras(SimConfig(cameras="nuscenes", surround_width=160, surround_height=90))
    assert [c.name for c in cams] == [n for n, *_ in NUSCENES_RIG] and len(cams) == 6
    for cam, (_, _, fov, _) in zip(cams, NUSCENES_RIG):
        assert math.degrees(2 * math.atan(cam.width / 2 / cam.K[0, 0])) == pytest.approx(fov)
    az = np.radians(np.arange(0, 360, 2.0))
    far = np.stack([50 * np.cos(az), 50 * np.sin(az), np.zeros_like(az), np.ones_like(az)], axis=1)
    seen = np.zeros(len(az), dtype=bool)
    for cam in cams:
        uvw = far @ cam.lidar_to_image.T
        u = uvw[:, 0] / uvw[:, 2]
        seen |= (uvw[:, 2] > 0) & (u >= 0) & (u < cam.width)
    assert seen.all()


def test_projected_bounds_front_straddling_behind():
    cam = look_camera("c", 0.0, 90.0, (0.0, 0.0, 0.0), 200, 100)  # f = 100, principal point (100, 50)
    front = box_corners(np.array([10.0, 0.0, 0.0]), np.array([2.0, 2.0, 2.0]), 0.0)
    # Nearest face at x = 9: corners at y, z = +-1 -> u = 100 -+ 100 / 9, v = 50 -+ 100 / 9.
    np.testing.assert_allclose(projected_bounds(front[None], cam)[0], [100 - 100 / 9, 50 - 100 / 9, 100 + 100 / 9, 50 + 100 / 9])
    behind = box_corners(np.array([-10.0, 0.0, 0.0]), np.array([2.0, 2.0, 2.0]), 0.0)
    assert np.isnan(projected_bounds(behind[None], cam)).all()
    around = box_corners(np.array([0.0, 3.0, 0.0]), np.array([10.0, 1.0, 1.0]), 0.0)  # from behind to ahead, on the left
    b = projected_bounds(around[None], cam)[0]
    assert np.isfinite(b).all() and b[0] < -1e3  # reaches far left (near the camera plane)


def test_truncation_and_occlusion_level_rules():
    rect = np.array([[0, 0, 10, 10], [-10, 0, 10, 10], [-30, -30, -20, -20], [np.nan] * 4])
    np.testing.assert_allclose(truncation(rect, 100, 100), [0.0, 0.5, 1.0, 1.0])
    np.testing.assert_array_equal(occlusion_level(np.array([1.0, 0.9, 0.6, 0.2, 0.0]), np.array([5, 5, 5, 5, 0])),
                                  [0, 0, 1, 2, 3])


def test_unoccluded_object_label_and_depth():
    cam = look_camera("c", 0.0, 70.0, (0.0, 0.0, 0.0), 320, 160)
    scene, view = _view([_obj(0, "Car", 15.0, 0.5, (4.0, 1.7, 1.5))], cam)
    (lab,) = make_labels(scene, view, np.array([42]))
    mask = view.instance_map == 0
    rows, cols = np.nonzero(mask)
    assert lab.occlusion == 0 and lab.visible_fraction == 1.0 and lab.truncation == 0.0 and lab.visible_in_image
    assert view.silhouette_pixels[0] == mask.sum() > 500
    np.testing.assert_array_equal(lab.box2d, [cols.min(), rows.min(), cols.max() + 1, rows.max() + 1])
    proj = projected_bounds(box_corners(lab.center, lab.size, lab.yaw)[None], cam)[0]
    # Pixels whose centre falls inside the projection: within a pixel of the projected box.
    assert proj[0] - 1 <= lab.box2d[0] and proj[1] - 1 <= lab.box2d[1] and lab.box2d[2] <= proj[2] + 1 and lab.box2d[3] <= proj[3] + 1
    assert lab.num_lidar_points == 42 and lab.attributes == ("vehicle.parked",)
    # Level camera at the origin: the rear face of the car (x = 13) has depth 13 exactly.
    centre_pixel = view.depth[int(rows.mean()), int(cols.mean())]
    assert centre_pixel == pytest.approx(13.0, abs=1e-3)
    assert np.isinf(view.depth[0, 0]) and view.instance_map[0, 0] == -1  # sky


@pytest.mark.parametrize("edge,level,fraction", [(0.5, 1, 0.80), (-0.3, 2, 0.30)])
def test_occlusion_by_a_nearer_object(edge, level, fraction):
    """A wide bin-like box at 7 m hides the car's left part (y > edge) from a camera at the origin."""
    cam = look_camera("c", 0.0, 70.0, (0.0, 0.0, 0.0), 320, 160)
    car_w, car_x = 1.6, 16.0
    wall_x = 7.0
    # The wall's right edge at y = e hides, on the car's rear face, y > e * car_rear_x / wall_front_x.
    wall_front = wall_x - 0.25
    y_edge = edge * wall_front / (car_x - 2.0)
    left = 6.0
    wall = _obj(1, "Bin", wall_x, (y_edge + left) / 2, (0.5, left - y_edge, 3.0))
    car = _obj(0, "Car", car_x, 0.0, (4.0, car_w, 1.5))
    scene, view = _view([car, wall], cam)
    labels = make_labels(scene, view, np.zeros(2, dtype=np.int64))
    assert [lab.kind for lab in labels] == ["Car"]  # the distractor is not labelled
    (lab,) = labels
    assert lab.occlusion == level
    assert lab.visible_fraction == pytest.approx(fraction, abs=0.08)
    # The 2D box is the visible extent: it starts right of the wall's edge.
    mask = view.instance_map == 1
    assert lab.box2d[0] >= np.nonzero(mask)[1].max() - 1


def test_truncated_and_hidden_and_outside_objects():
    cam = look_camera("c", 0.0, 70.0, (0.0, 0.0, 0.0), 320, 160)
    f = cam.K[0, 0]
    x = 12.0
    y_border = x * cam.K[0, 2] / f  # y whose projection is u = 0 (left border) at depth x
    objects = [
        _obj(0, "Car", x + 0.8, y_border, (1.6, 1.6, 1.5), yaw=0.0),  # centred on the left border: ~half outside
        _obj(1, "Pedestrian", 30.0, 0.0, (0.6, 0.6, 1.7)),  # behind the wall below
        _obj(2, "Bin", 10.0, 0.0, (0.4, 3.0, 2.5)),
        _obj(3, "Car", -10.0, 0.0, (4.0, 1.7, 1.5)),  # behind the camera
    ]
    scene, view = _view(objects, cam)
    labels = {lab.instance: lab for lab in make_labels(scene, view, np.array([5, 0, 0, 7]))}
    assert set(labels) == {0, 1}
    # Level camera at the origin: u = cx - f y / x. The rear face (x = 12) gives the left end, the front
    # face's right corner (x = 13.6) the right end; rows stay inside the image.
    u_left = cam.K[0, 2] - f * (y_border + 0.8) / 12.0
    u_right = cam.K[0, 2] - f * (y_border - 0.8) / 13.6
    assert labels[0].truncation == pytest.approx(-u_left / (u_right - u_left), abs=1e-6)
    assert labels[0].box2d[0] == 0.0 and labels[0].visible_in_image
    hidden = labels[1]
    assert not hidden.visible_in_image and hidden.occlusion == 3 and hidden.num_lidar_points == 0
    assert view.silhouette_pixels[1] > 0 and (view.instance_map == 1).sum() == 0


def test_image_and_lidar_agree():
    """LiDAR points of an object project onto pixels of the same object (measured: ~99 %)."""
    agree = total = 0
    for index in range(2):
        frame = simulate_frame(SimConfig(seed=5, range_noise=0.0), index)
        view = frame.views[0]
        cam = view.camera
        obj = frame.point_instance >= 0
        pts = frame.points[obj, :3].astype(np.float64)
        uvw = np.c_[pts, np.ones(len(pts))] @ cam.lidar_to_image.T
        front = uvw[:, 2] > 0.5
        u = np.floor(uvw[front, 0] / uvw[front, 2]).astype(int)
        v = np.floor(uvw[front, 1] / uvw[front, 2]).astype(int)
        inside = (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
        inst = frame.point_instance[obj][front][inside]
        agree += int((view.instance_map[v[inside], u[inside]] == inst).sum())
        total += int(inside.sum())
        # Labels count the LiDAR points of their object.
        for lab in frame.labels[0]:
            assert lab.num_lidar_points == int((frame.point_instance == lab.instance).sum())
    assert total > 2000
    assert agree / total >= 0.95, agree / total


def test_appearance_pole_grey_person_banded_cars_varied():
    cam = look_camera("c", 0.0, 40.0, (0.0, 0.0, 0.0), 400, 200)
    objects = [_obj(0, "Pole", 8.0, 1.0, (0.2, 0.2, 2.0)), _obj(1, "Pedestrian", 8.0, -1.0, (0.6, 0.6, 1.75))]
    objects += [_obj(2 + i, "Car", 25.0 + 6 * (i // 3), -6.0 + 6.0 * (i % 3), (4.0, 1.7, 1.5)) for i in range(6)]
    scene, view = _view(objects, cam, seed=3)
    img = view.image.astype(np.float64)
    pole = img[view.instance_map == 0]
    assert (pole.max(axis=1) - pole.min(axis=1)).mean() < 20  # grey metal
    rows = np.nonzero(view.instance_map == 1)[0]
    person = view.instance_map == 1
    top, bottom = rows.min(), rows.max()
    row = np.arange(img.shape[0])[:, None]

    def band(a: float, b: float) -> np.ndarray:
        """Mean colour of the person's pixels between fractions a and b of its height from the top."""
        return img[person & (row >= top + a * (bottom - top)) & (row < top + b * (bottom - top))].mean(axis=0)

    head, torso, legs = band(0.0, 0.12), band(0.25, 0.45), band(0.65, 0.95)
    assert np.abs(head - torso).max() > 25 and np.abs(torso - legs).max() > 25
    paints = np.array([img[view.instance_map == k].mean(axis=0) for k in range(2, 8)])
    distinct = {tuple(np.round(p / 40)) for p in paints}
    assert len(distinct) >= 3


def test_rendering_is_deterministic():
    cfg = SimConfig(seed=2, image_width=310, image_height=94)
    a, b = simulate_frame(cfg, 4), simulate_frame(cfg, 4)
    assert np.array_equal(a.views[0].image, b.views[0].image)
    assert np.array_equal(a.views[0].instance_map, b.views[0].instance_map)
    assert a.views[0].image.shape == (94, 310, 3) and a.views[0].image.std() > 20


def test_tone_sets_brightness_and_saturation():
    from dataclasses import replace as _replace

    from ragno.data.synthetic.frame import tone
    from ragno.data.synthetic.records import CameraView, SimConfig

    img = np.array([[[200, 100, 0], [10, 20, 30]]], dtype=np.uint8)
    view = CameraView(image=img, camera=None, instance_map=np.zeros((1, 2), np.int32), depth=np.zeros((1, 2), np.float32))
    assert tone(view, SimConfig()) is view  # 1, 1: unchanged
    grey = tone(view, SimConfig(image_saturation=0.0)).image
    assert (grey == grey[..., :1]).all() and grey[0, 0, 0] == 100 and grey[0, 1, 0] == 20
    bright = tone(view, SimConfig(image_brightness=1.5)).image
    assert bright[0, 1].tolist() == [15, 30, 45] and bright[0, 0].tolist() == [255, 150, 0]  # clipped at 255
    half = tone(_replace(view), SimConfig(image_saturation=0.5)).image
    assert half[0, 0].tolist() == [150, 100, 50]

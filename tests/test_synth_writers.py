"""Synthetic dataset writers: KITTI and nuScenes layouts read back by the readers, resuming, refusing.

Hand-made frames check exact values (label lines, calibration, boxes, rings); small simulated frames
check that the readers load the simulator's output with no special case.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from ragno.data.kitti import KittiReader, parse_calib
from ragno.data.nuscenes import NuScenesReader
from ragno.data.quaternion import quaternion_to_matrix
from ragno.data.synthetic import CameraModel, CameraView, ObjectLabel, SensorPreset, SimConfig, SimFrame, SimObject, simulate_frame
from ragno.data.synthetic.cache import MANIFEST, MIN_FRAMES_PER_WORKER, make_sim_config, make_writer, synthesize
from ragno.data.synthetic.files import TMP_SUFFIX, split_frames
from ragno.data.synthetic.write_kitti import calib_text, kitti_calib
from ragno.data.synthetic.write_nuscenes import matrix_to_quaternion, visibility_token
from ragno.errors import ConfigError, DataError

# The simulator's LiDAR frame (x forward, y left, z up) -> camera axes (x right, y down, z forward).
PERM = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def camera(name: str, yaw: float = 0.0, w: int = 320, h: int = 96, f: float = 500.0,
           t: tuple[float, float, float] = (0.0, -0.08, -0.27)) -> CameraModel:
    """A level pinhole camera looking along azimuth ``yaw``; ``t`` is the translation of lidar_to_cam."""
    T = np.eye(4)
    T[:3, :3] = PERM @ rz(-yaw)
    T[:3, 3] = t
    K = np.array([[f, 0.0, w / 2], [0.0, f, h / 2], [0.0, 0.0, 1.0]])
    return CameraModel(name=name, K=K, width=w, height=h, lidar_to_cam=T)


def scan(elevations_deg: list[float], azimuths_deg: list[float], r: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """Points (float32 [P, 4]) row after row, each row counter-clockwise from azimuth 0, and their rows."""
    el = np.deg2rad(np.repeat(elevations_deg, len(azimuths_deg)))
    az = np.deg2rad(np.tile(azimuths_deg, len(elevations_deg)))
    xyz = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], axis=1)
    intensity = np.linspace(0.0, 1.0, len(el))[:, None]
    ring = np.repeat(np.arange(len(elevations_deg)), len(azimuths_deg))
    return np.concatenate([xyz, intensity], axis=1).astype(np.float32), ring


def view(cam: CameraModel, seed: int = 0) -> CameraView:
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, (cam.height, cam.width, 3), dtype=np.uint8)
    return CameraView(img, cam, np.full((cam.height, cam.width), -1, np.int32), np.full((cam.height, cam.width), np.inf, np.float32))


def label(kind: str, center, size, yaw: float, box2d, instance: int, **kw) -> ObjectLabel:
    args = dict(truncation=0.0, occlusion=0, num_lidar_points=0, visible_in_image=True, attributes=())
    args.update(kw)
    return ObjectLabel(kind, np.array(center, float), np.array(size, float), yaw, np.array(box2d, float), instance=instance, **args)


def sensor(n: int) -> SensorPreset:
    return SensorPreset("custom", tuple(np.linspace(2, -24, n)), (0.0,) * n, 1.73, 0.2)


def kitti_frame(index: int = 0) -> SimFrame:
    points, ring = scan([1.0, -5.0, -10.0], [10.0, 100.0, 190.0, 280.0])
    labels = (
        label("Car", [10.0, 2.0, -1.0], [4.0, 1.6, 1.5], 0.3, [12.3, 20.5, 100.25, 80.0], 0, occlusion=1),
        label("Pedestrian", [5.0, -1.0, -0.9], [0.8, 0.6, 1.7], -3.0, [250.0, 10.0, 320.0, 96.0], 1, truncation=0.3),
    )
    objects = (
        SimObject("Car", labels[0].center, labels[0].size, 0.3, True, 0),
        SimObject("Pedestrian", labels[1].center, labels[1].size, -3.0, True, 1),
        SimObject("Pole", np.array([7.0, 3.0, -0.5]), np.array([0.3, 0.3, 3.0]), 0.0, False, 2),
    )
    return SimFrame(0, index, points, ring, np.full(len(ring), -1, np.int32), sensor(3), objects,
                    (view(camera("image_2"), index),), (labels,))


def test_kitti_calib_is_the_camera_as_kitti_writes_it():
    cam = camera("image_2")
    calib = kitti_calib(cam)
    np.testing.assert_allclose(calib.lidar_to_image("image_2").numpy(), cam.lidar_to_image, atol=1e-9)
    # camera 2 sits 6 cm left of camera 0, the rectified reference: P2 = K [I | (0.06, 0, 0)]
    assert float(calib.P2[0, 3]) == pytest.approx(500.0 * 0.06)
    assert float(calib.P3[0, 3]) == pytest.approx(-500.0 * 0.48)
    assert calib.Tr_velo_to_cam[:, 3].tolist() == pytest.approx([-0.06, -0.08, -0.27])
    assert torch.equal(calib.R0_rect, torch.eye(3, dtype=torch.float64))


def test_calib_text_parses_back(tmp_path: Path):
    calib = kitti_calib(camera("image_2", yaw=0.1, t=(0.1, -0.2, 0.3)))
    text = calib_text(calib)
    assert [line.split(":")[0] for line in text.splitlines()] == [
        "P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo"]
    assert [len(line.split()) - 1 for line in text.splitlines()] == [12, 12, 12, 12, 9, 12, 12]
    (tmp_path / "c.txt").write_text(text)
    back = parse_calib(tmp_path / "c.txt")
    for key in ("P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo"):
        torch.testing.assert_close(getattr(back, key), getattr(calib, key), rtol=1e-11, atol=1e-12)


def _write_hand_kitti(root: Path) -> SimFrame:
    writer = make_writer("kitti", root, SimConfig())
    frame = kitti_frame()
    writer.write_frame(frame)
    writer.finish(1, 0.0)
    return frame


def test_kitti_label_lines_hand_computed(tmp_path: Path):
    _write_hand_kitti(tmp_path)
    lines = (tmp_path / "training/label_2/000000.txt").read_text().splitlines()
    # location = bottom centre in camera 0: (-y - 0.06, -z - 0.08 + h/2, x - 0.27); rotation_y = -yaw - pi/2;
    # alpha = rotation_y - atan2(loc x, loc z). The pole (a distractor) has no line.
    assert lines == [
        "Car 0.00 1 -1.66 12.30 20.50 100.25 80.00 1.50 1.60 4.00 -2.06 1.67 9.73 -1.87",
        "Pedestrian 0.30 0 1.23 250.00 10.00 320.00 96.00 1.70 0.60 0.80 0.94 1.67 4.73 1.43",
    ]
    assert (tmp_path / "ImageSets/trainval.txt").read_text() == "000000\n"
    assert (tmp_path / "ImageSets/train.txt").read_text() == "000000\n"
    assert (tmp_path / "ImageSets/val.txt").read_text() == ""


def test_kitti_reader_reads_a_hand_made_frame(tmp_path: Path):
    frame = _write_hand_kitti(tmp_path)
    s = KittiReader(tmp_path, split="trainval", num_layers=3)[0]
    assert torch.equal(s.points, torch.from_numpy(frame.points))
    assert s.layer.tolist() == frame.ring.tolist()
    assert torch.equal(s.image, torch.from_numpy(frame.views[0].image))
    np.testing.assert_allclose(s.lidar_to_image.numpy(), frame.views[0].camera.lidar_to_image, atol=1e-9)
    assert s.boxes.names == ("Car", "Pedestrian") and s.boxes.label.tolist() == [0, 1]
    torch.testing.assert_close(s.boxes.center, torch.tensor([[10.0, 2.0, -1.0], [5.0, -1.0, -0.9]]), atol=0.01, rtol=0)
    torch.testing.assert_close(s.boxes.size, torch.tensor([[4.0, 1.6, 1.5], [0.8, 0.6, 1.7]]), atol=0.01, rtol=0)
    torch.testing.assert_close(s.boxes.yaw, torch.tensor([0.3, -3.0]), atol=0.01, rtol=0)
    assert s.boxes.truncated.tolist() == pytest.approx([0.0, 0.3]) and s.boxes.occluded.tolist() == [1, 0]


def nuscenes_frame(index: int = 0) -> SimFrame:
    yaws = {"CAM_FRONT": 0.0, "CAM_FRONT_LEFT": 0.96, "CAM_FRONT_RIGHT": -0.96, "CAM_BACK": math.pi,
            "CAM_BACK_LEFT": 1.9, "CAM_BACK_RIGHT": -1.9}
    cams = [camera(n, yaw=y, w=160, h=90, f=100.0, t=(0.0, 0.3, -0.7)) for n, y in yaws.items()]
    elevations = list(np.linspace(10.0, -30.0, 32))
    points, ring = scan(elevations, [0.5, 90.0, 180.0, 270.0, 359.0])
    instance = np.full(len(ring), -1, np.int32)
    instance[:3] = 0  # three returns on the car
    objects = (
        SimObject("Car", np.array([10.0, 1.0, -0.8]), np.array([4.2, 1.7, 1.5]), 0.4, True, 0),
        SimObject("Cyclist", np.array([-8.0, -2.0, -0.9]), np.array([1.8, 0.6, 1.7]), 2.5, True, 1),
        SimObject("Van-like", np.array([15.0, -4.0, -0.6]), np.array([5.0, 2.0, 2.2]), 0.0, False, 2),
    )
    back = label("Cyclist", objects[1].center, objects[1].size, 2.5, [0, 0, 10, 10], 1,
                 attributes=("cycle.with_rider",), visible_fraction=0.7)
    labels = tuple((back,) if c.name == "CAM_BACK" else () for c in cams)
    return SimFrame(0, index, points, ring, instance, SensorPreset("custom", tuple(elevations), (0.0,) * 32, 1.84, 0.2),
                    objects, tuple(view(c, k) for k, c in enumerate(cams)), labels)


@pytest.fixture()
def hand_nuscenes(tmp_path: Path) -> tuple[Path, SimFrame]:
    writer = make_writer("nuscenes", tmp_path, SimConfig(sensor="hdl32", cameras="nuscenes"))
    frame = nuscenes_frame()
    writer.write_frame(frame)
    writer.finish(1, 0.0)
    return tmp_path, frame


def test_nuscenes_points_and_rings(hand_nuscenes):
    root, frame = hand_nuscenes
    (lidar,) = (root / "samples/LIDAR_TOP").glob("*.pcd.bin")
    raw = np.fromfile(lidar, dtype=np.float32).reshape(-1, 5)
    # LIDAR_TOP axes: x right, y forward; ring 0 = lowest laser; intensity 0-255
    np.testing.assert_array_equal(raw[:, 0], -frame.points[:, 1])
    np.testing.assert_array_equal(raw[:, 1], frame.points[:, 0])
    np.testing.assert_allclose(raw[:, 3], frame.points[:, 3] * 255, rtol=1e-6)
    np.testing.assert_array_equal(raw[:, 4], 31 - frame.ring)


def test_nuscenes_reader_reads_a_hand_made_frame(hand_nuscenes):
    root, frame = hand_nuscenes
    reader = NuScenesReader(root)
    assert len(reader) == 6 and reader.frame_ids[0].endswith("/CAM_FRONT")
    front, back = reader[0], reader[reader.frame_ids.index(reader.frame_ids[0].split("/")[0] + "/CAM_BACK")]
    # CAM_FRONT looks along the LiDAR's x: F is the simulator's frame. The van-like shape is not annotated.
    assert front.boxes.names == ("vehicle.car",) and front.boxes.label.tolist() == [0]
    torch.testing.assert_close(front.boxes.center, torch.tensor([[10.0, 1.0, -0.8]]), atol=1e-4, rtol=0)
    torch.testing.assert_close(front.boxes.size, torch.tensor([[4.2, 1.7, 1.5]]), atol=1e-4, rtol=0)
    torch.testing.assert_close(front.boxes.yaw, torch.tensor([0.4]), atol=1e-4, rtol=0)
    # CAM_BACK: F turned by pi, so (x, y) -> (-x, -y) and yaw -> yaw - pi; the rider makes a Cyclist
    assert back.boxes.names == ("vehicle.bicycle",) and back.boxes.label.tolist() == [2]
    torch.testing.assert_close(back.boxes.center, torch.tensor([[8.0, 2.0, -0.9]]), atol=1e-4, rtol=0)
    torch.testing.assert_close(back.boxes.yaw, torch.tensor([2.5 - math.pi]), atol=1e-4, rtol=0)
    # every point the front camera keeps projects into its image, and its layer is the simulated row
    el = np.rad2deg(np.arctan2(front.points[:, 2].numpy(), np.hypot(front.points[:, 0].numpy(), front.points[:, 1].numpy())))
    rows = np.abs(el[:, None] - np.linspace(10.0, -30.0, 32)[None]).argmin(1)
    assert len(rows) > 0 and front.layer.tolist() == rows.tolist()
    np.testing.assert_allclose(front.lidar_to_image.numpy(), frame.views[0].camera.lidar_to_image, atol=1e-6)


def test_nuscenes_tables(hand_nuscenes):
    root, _ = hand_nuscenes
    t = {p.stem: json.loads(p.read_text()) for p in (root / "v1.0-mini").glob("*.json")}
    assert {"scene", "sample", "sample_data", "calibrated_sensor", "sensor", "ego_pose", "sample_annotation",
            "instance", "category", "attribute", "visibility", "log"} <= set(t)
    attr = {a["token"]: a["name"] for a in t["attribute"]}
    ann = {a["size"][1]: a for a in t["sample_annotation"]}  # by length
    assert len(ann) == 2 and ann[4.2]["num_lidar_pts"] == 3 and ann[1.8]["num_lidar_pts"] == 0
    assert ann[4.2]["size"] == [1.7, 4.2, 1.5]  # nuScenes w, l, h
    assert [attr[a] for a in ann[1.8]["attribute_tokens"]] == ["cycle.with_rider"]
    assert ann[1.8]["visibility_token"] == "3" and ann[4.2]["visibility_token"] == "1"
    lidar = next(c for c in t["calibrated_sensor"] if c["camera_intrinsic"] == [])
    # LIDAR_TOP: x right, y forward = a -90 degree yaw; at the sensor's mount height
    assert lidar["rotation"] == pytest.approx([math.cos(math.pi / 4), 0, 0, -math.sin(math.pi / 4)])
    assert lidar["translation"] == pytest.approx([0.985793, 0.0, 1.84])
    assert len({p["timestamp"] for p in t["ego_pose"]}) == 1 and len(t["ego_pose"]) == 7
    assert "night" not in t["scene"][0]["description"].lower()


def test_matrix_to_quaternion_inverts_quaternion_to_matrix():
    g = torch.Generator().manual_seed(0)
    q = torch.randn(50, 4, generator=g, dtype=torch.float64)
    q = torch.cat([q, torch.tensor([[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0], [1.0, 0.0, 0.0, 0.0]], dtype=torch.float64)])
    q = q / q.norm(dim=1, keepdim=True)
    q = torch.where(q[:, :1] < 0, -q, q)
    R = quaternion_to_matrix(q).numpy()
    back = np.array([matrix_to_quaternion(r) for r in R])
    np.testing.assert_allclose(back, q.numpy(), atol=1e-12)


def test_visibility_bins():
    assert [visibility_token(v) for v in (0.0, 0.4, 0.41, 0.6, 0.79, 1.0)] == ["1", "1", "2", "2", "3", "4"]


def test_split_frames():
    assert [list(r) for r in split_frames(10, 0.2)] == [list(range(8)), [8, 9]]
    assert [list(r) for r in split_frames(3, 0.2)] == [[0, 1], [2]]
    with pytest.raises(ConfigError, match="val_fraction"):
        split_frames(3, 1.5)


def test_sim_config_options():
    cfg = make_sim_config("nuscenes", None, 4, {"surround_width": 320, "num_labelled": [2, 3]})
    assert (cfg.sensor, cfg.cameras, cfg.seed, cfg.num_labelled) == ("hdl32", "nuscenes", 4, (2, 3))
    assert make_sim_config("kitti", None, 0).sensor == "hdl64"
    with pytest.raises(ConfigError, match="sim: unknown simulator option.*'colour'"):
        make_sim_config("kitti", None, 0, {"colour": 1})
    with pytest.raises(ConfigError, match="format='waymo'"):
        make_sim_config("waymo", None, 0)


def test_nuscenes_needs_a_32_laser_sensor(tmp_path: Path):
    with pytest.raises(ConfigError, match="sensor='hdl64' has 64 lasers.*hdl32"):
        make_writer("nuscenes", tmp_path, SimConfig(sensor="hdl64", cameras="nuscenes"))


# --- simulated frames --------------------------------------------------------------------------

SMALL = {"image_width": 310, "image_height": 94, "surround_width": 160, "surround_height": 90}


def small_config(fmt: str, seed: int = 0, **kw) -> SimConfig:
    return make_sim_config(fmt, kw.pop("sensor", None), seed, {**SMALL, **kw})


@pytest.fixture(scope="module")
def sim_kitti(tmp_path_factory) -> tuple[Path, SimConfig]:
    root = tmp_path_factory.mktemp("kitti")
    config = small_config("kitti", seed=5)
    synthesize(make_writer("kitti", root, config), config, frames=2, val_fraction=0.5, progress=False)
    return root, config


def test_simulated_kitti_loads_with_exact_layers_and_labels(sim_kitti):
    root, config = sim_kitti
    reader = KittiReader(root, split="trainval")
    assert reader.frame_ids == ["000000", "000001"]
    assert KittiReader(root, split="val").frame_ids == ["000001"]
    for i in range(2):
        s, frame = reader[i], simulate_frame(config, i)
        assert torch.equal(s.points, torch.from_numpy(frame.points))
        assert torch.equal(s.image, torch.from_numpy(frame.views[0].image))
        # layer recovery from the scan order finds exactly the simulated rows
        assert torch.unique(s.layer).numel() == frame.sensor.num_layers == 64
        assert s.layer.tolist() == frame.ring.tolist()
        labels = frame.labels[0]
        assert len(labels) > 0 and len(s.boxes) == len(labels)
        assert s.boxes.names == tuple(lab.kind for lab in labels)
        assert not set(s.boxes.names) & {"Pole", "Tree", "Bin", "Trailer", "Van-like", "Misc", "DontCare"}
        f32 = dict(dtype=torch.float32)
        # KITTI stores 2 decimals: within 0.01 m / 0.01 rad
        torch.testing.assert_close(s.boxes.center, torch.tensor(np.array([lab.center for lab in labels]), **f32), atol=0.01, rtol=0)
        torch.testing.assert_close(s.boxes.size, torch.tensor(np.array([lab.size for lab in labels]), **f32), atol=0.006, rtol=0)
        dyaw = (s.boxes.yaw - torch.tensor([lab.yaw for lab in labels], **f32) + math.pi) % (2 * math.pi) - math.pi
        assert float(dyaw.abs().max()) <= 0.006
        torch.testing.assert_close(s.boxes.box2d, torch.tensor(np.array([lab.box2d for lab in labels]), **f32), atol=0.006, rtol=0)
        assert s.boxes.occluded.tolist() == [lab.occlusion for lab in labels]


def test_simulated_nuscenes_boxes_in_f_frame(tmp_path: Path):
    config = small_config("nuscenes", seed=2)
    report = synthesize(make_writer("nuscenes", tmp_path, config), config, frames=1, val_fraction=0.0, progress=False)
    assert report.written == 1
    frame = simulate_frame(config, 0)
    reader = NuScenesReader(tmp_path, day_only=True)
    assert len(reader) == 6
    n_boxes = 0
    for i in range(len(reader)):
        s = reader[i]
        cam = next(v.camera for v in frame.views if v.camera.name == s.info.camera)
        axis = cam.cam_to_lidar[:3, 2]  # optical axis in the LiDAR frame: F's x axis is its azimuth
        psi = math.atan2(axis[1], axis[0])
        R = torch.tensor(rz(-psi))
        assert s.layer.min() >= 0 and s.layer.max() <= 31
        for k in range(len(s.boxes)):
            c = s.boxes.center[k].double()
            sim_c = torch.stack([R @ torch.tensor(o.center, dtype=torch.float64) for o in frame.objects])
            j = int((sim_c - c).norm(dim=1).argmin())
            o = frame.objects[j]
            assert o.labelled
            assert float((sim_c[j] - c).norm()) < 1e-3
            torch.testing.assert_close(s.boxes.size[k].double(), torch.tensor(o.size, dtype=torch.float64), atol=1e-3, rtol=0)
            dyaw = (float(s.boxes.yaw[k]) - (o.yaw - psi) + math.pi) % (2 * math.pi) - math.pi
            assert abs(dyaw) < 1e-3
            assert int(s.boxes.label[k]) == ("Car", "Pedestrian", "Cyclist").index(o.kind)
            n_boxes += 1
    assert n_boxes > 0


# --- resuming and refusing ------------------------------------------------------------------------


def _mtimes(root: Path) -> dict[str, int]:
    return {str(p.relative_to(root)): p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file()}


def test_kitti_resumes_after_a_kill(tmp_path: Path):
    config = small_config("kitti", seed=1, azimuth_res_deg=0.8)
    writer = make_writer("kitti", tmp_path, config)
    first = synthesize(writer, config, frames=3, val_fraction=0.2, progress=False)
    assert (first.written, first.reused) == (3, 0)
    before = _mtimes(tmp_path)
    good = (tmp_path / "training/velodyne/000001.bin").read_bytes()
    # a kill: frame 1 lost its marker (label written last), frame 2 left a temp file instead of its image
    (tmp_path / "training/label_2/000001.txt").unlink()
    (tmp_path / "training/image_2/000002.png").rename(tmp_path / f"training/image_2/000002.png.999{TMP_SUFFIX}")
    again = synthesize(writer, config, frames=5, val_fraction=0.2, progress=False)
    assert (again.written, again.reused) == (4, 1)
    assert not list(tmp_path.rglob(f"*{TMP_SUFFIX}"))
    after = _mtimes(tmp_path)
    for name in ("velodyne/000000.bin", "image_2/000000.png", "calib/000000.txt", "label_2/000000.txt"):
        assert after[f"training/{name}"] == before[f"training/{name}"], name  # untouched frame not rewritten
    assert (tmp_path / "training/velodyne/000001.bin").read_bytes() == good  # rewritten identically
    for i in range(5):
        assert writer.frame_done(i)
    assert (tmp_path / "ImageSets/train.txt").read_text().split() == ["000000", "000001", "000002", "000003"]
    assert (tmp_path / "ImageSets/val.txt").read_text().split() == ["000004"]
    assert json.loads((tmp_path / MANIFEST).read_text())["complete"] is True
    third = synthesize(writer, config, frames=5, val_fraction=0.2, progress=False)
    assert (third.written, third.reused) == (0, 5) and _mtimes(tmp_path) == after  # nothing rewritten


def test_nuscenes_resumes_and_extends(tmp_path: Path):
    config = small_config("nuscenes", seed=3, azimuth_res_deg=0.8)
    writer = make_writer("nuscenes", tmp_path, config, {"frames_per_scene": 2})
    synthesize(writer, config, frames=2, val_fraction=0.0, progress=False)
    frag = tmp_path / ".ragno_synth/nuscenes/000001.json"
    frag.unlink()  # killed before the frame's marker
    report = synthesize(writer, config, frames=3, val_fraction=0.5, progress=False)
    assert (report.written, report.reused) == (2, 1)
    t = {n: json.loads((tmp_path / f"v1.0-mini/{n}.json").read_text()) for n in ("scene", "sample", "sample_data")}
    assert [s["name"] for s in t["scene"]] == ["scene-0000", "scene-0001"]
    assert [s["nbr_samples"] for s in t["scene"]] == [2, 1]
    samples = {s["token"]: s for s in t["sample"]}
    first = samples[t["scene"][0]["first_sample_token"]]
    assert samples[first["next"]]["prev"] == first["token"] and samples[first["next"]]["next"] == ""
    assert len(t["sample_data"]) == 3 * 7
    assert json.loads((tmp_path / "ragno_scene_splits.json").read_text()) == {"train": ["scene-0000"], "val": ["scene-0001"]}
    assert len(NuScenesReader(tmp_path)) == 3 * 6
    assert not list(tmp_path.rglob(f"*{TMP_SUFFIX}"))
    before = _mtimes(tmp_path)
    assert synthesize(writer, config, frames=3, val_fraction=0.5, progress=False).written == 0
    assert _mtimes(tmp_path) == before  # a finished dataset is left as it is


def test_refuses_a_folder_of_another_config(tmp_path: Path):
    config = small_config("kitti", seed=1, azimuth_res_deg=0.8)
    synthesize(make_writer("kitti", tmp_path, config), config, frames=1, progress=False)
    other = small_config("kitti", seed=2, azimuth_res_deg=0.8)
    msg = r"ragno_synth.json: the folder holds a synthetic dataset made with a different config.*sim.seed 1 != 2"
    with pytest.raises(DataError, match=msg):
        synthesize(make_writer("kitti", tmp_path, other), other, frames=1, progress=False)


def test_refuses_a_foreign_folder(tmp_path: Path):
    (tmp_path / "notes.txt").write_text("mine")
    config = small_config("kitti")
    with pytest.raises(DataError, match="not empty and has no ragno_synth.json"):
        synthesize(make_writer("kitti", tmp_path, config), config, frames=1, progress=False)
    assert os.listdir(tmp_path) == ["notes.txt"]  # nothing left behind


@pytest.mark.slow
def test_worker_processes_write_the_same_frames(tmp_path: Path):
    config = make_sim_config("kitti", None, 4, {"image_width": 64, "image_height": 24, "azimuth_res_deg": 2.0})
    n = 2 * MIN_FRAMES_PER_WORKER
    pooled = synthesize(make_writer("kitti", tmp_path / "a", config), config, frames=n, workers=2, progress=False)
    single = synthesize(make_writer("kitti", tmp_path / "b", config), config, frames=n, workers=1, progress=False)
    assert (pooled.workers, single.workers, pooled.written) == (2, 1, n)
    files = sorted(p.relative_to(tmp_path / "b") for p in (tmp_path / "b/training").rglob("*.*"))
    assert len(files) == 4 * n
    for f in files:
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f

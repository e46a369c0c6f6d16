"""nuScenes reader: quaternion maths, a hand-computed fake dataset, and every real keyframe x camera
checked against an independent pyquaternion computation."""

from __future__ import annotations

import json
import logging
import math
import os
import re
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import torch
from pyquaternion import Quaternion

from ragno.data.nuscenes import NUM_LAYERS, NuScenesReader, category_class, clipped_box2d
from ragno.data.quaternion import invert_rigid, quaternion_to_matrix, rigid_transform, transform_points, yaw_of
from ragno.errors import ConfigError, DataError
from ragno.geometry import box_corners, in_image, project
from ragno.structures import IGNORE, Sample

# ----------------------------------------------------------------------------- quaternion maths


def test_quaternion_known_rotations() -> None:
    h = math.sqrt(0.5)
    rz90 = quaternion_to_matrix(torch.tensor([h, 0.0, 0.0, h]))
    assert torch.allclose(rz90, torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype=torch.float64), atol=1e-15)
    rx180 = quaternion_to_matrix(torch.tensor([0.0, 1.0, 0.0, 0.0]))
    assert torch.allclose(rx180, torch.diag(torch.tensor([1.0, -1, -1], dtype=torch.float64)))
    # not normalised: still the identity; the nuScenes front camera quaternion maps z_cam to x_ego
    assert torch.equal(quaternion_to_matrix(torch.tensor([2.0, 0, 0, 0])), torch.eye(3, dtype=torch.float64))
    front = quaternion_to_matrix(torch.tensor([0.5, -0.5, 0.5, -0.5]))
    assert torch.allclose(front, torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=torch.float64))
    assert rz90.dtype == torch.float64
    with pytest.raises(ValueError, match="zero norm"):
        quaternion_to_matrix(torch.zeros(4))
    with pytest.raises(ValueError, match="4 components"):
        quaternion_to_matrix(torch.zeros(3))


def test_quaternion_matches_pyquaternion_batched() -> None:
    q = torch.randn(50, 4, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    ours = quaternion_to_matrix(q.reshape(5, 10, 4)).reshape(50, 3, 3)
    ref = torch.tensor(np.stack([Quaternion(*v.tolist()).normalised.rotation_matrix for v in q]))
    assert torch.allclose(ours, ref, atol=1e-14)
    assert torch.allclose(yaw_of(quaternion_to_matrix(torch.tensor([math.cos(1.0), 0, 0, math.sin(1.0)]))),
                          torch.tensor(2.0, dtype=torch.float64))


def test_rigid_transform_and_inverse() -> None:
    h = math.sqrt(0.5)
    T = rigid_transform(torch.tensor([h, 0.0, 0.0, h]), torch.tensor([1.0, 2.0, 3.0]))
    p = transform_points(T, torch.tensor([[1.0, 0.0, 0.0]]))
    assert torch.allclose(p, torch.tensor([[1.0, 3.0, 3.0]], dtype=torch.float64))  # x -> y, then + t
    assert torch.allclose(invert_rigid(T) @ T, torch.eye(4, dtype=torch.float64), atol=1e-15)
    assert torch.allclose(transform_points(invert_rigid(T), p), torch.tensor([[1.0, 0, 0]], dtype=torch.float64))


# ----------------------------------------------------------------------------- fake dataset

H2 = math.sqrt(0.5)
Q_EGO = [H2, 0.0, 0.0, H2]  # ego yaw 90 deg in the global frame: ego x = global y
Q_FRONT = [0.5, -0.5, 0.5, -0.5]  # camera z = ego x, camera x = -ego y, camera y = -ego z
Q_LEFT = [H2, -H2, 0.0, 0.0]  # camera z = ego y, camera x = ego x, camera y = -ego z
K = [[50.0, 0.0, 32.0], [0.0, 50.0, 24.0], [0.0, 0.0, 1.0]]  # 64 x 48 images

# LiDAR frame = ego axes, origin 1.8 m above the ego origin. Columns: x, y, z, intensity, ring.
FAKE_POINTS = np.array(
    [
        [10, 0, 0, 100, 5],  # CAM_FRONT centre pixel
        [10, 2, 0, 255, 31],
        [10, 0, -1, 0, 0],
        [-5, 0, 0, 7, 3],  # behind both cameras
        [10, -20, 0, 7, 3],  # right of CAM_FRONT's view, behind CAM_FRONT_LEFT
        [np.nan, 0, 0, 7, 3],
        [0, 10, 0, 50, 10],  # CAM_FRONT_LEFT
    ],
    dtype=np.float32,
)


def _to_global(x: float, y: float, z: float) -> list[float]:
    """Ego (at the LiDAR's time) -> global for the fake pose: ego yaw 90 deg at (100, 50, 0)."""
    return [100.0 - y, 50.0 + x, z]


def _yaw_q(yaw_deg: float) -> list[float]:
    a = math.radians(yaw_deg) / 2
    return [math.cos(a), 0.0, 0.0, math.sin(a)]


# (token, category, ego-frame centre, size w l h, ego yaw deg, attributes, num_lidar_pts)
FAKE_BOXES = [
    ("car", "vehicle.car", (11, 0, 1.8), (2, 2, 2), 0, [], 50),
    ("ped", "human.pedestrian.adult", (10, -2, 1.8), (0.6, 0.8, 1.7), 30, [], 9),
    ("bike_rider", "vehicle.bicycle", (12, 1, 1.8), (0.6, 1.8, 1.5), 0, ["a_rider"], 9),
    ("bike_parked", "vehicle.bicycle", (12, -1, 1.8), (0.6, 1.8, 1.5), 0, ["a_norider"], 9),
    ("moto", "vehicle.motorcycle", (14, 0, 1.8), (0.8, 2.0, 1.5), 0, ["a_rider"], 9),
    ("barrier", "movable_object.barrier", (15, 0, 1.8), (2.0, 0.5, 1.0), 0, [], 0),
    ("behind", "vehicle.car", (-10, 0, 1.8), (2, 4, 1.5), 0, [], 9),
    ("left_ped", "human.pedestrian.adult", (0, 8, 1.8), (0.6, 0.6, 1.7), 0, [], 9),
]
CATEGORIES = sorted({b[1] for b in FAKE_BOXES})


def _write_fake(root: Path, attribute: bool = True, keyframes: int = 1) -> Path:
    """Two scenes (day, night) of ``keyframes`` identical keyframes each, cameras CAM_FRONT and
    CAM_FRONT_LEFT. The car moves 1 m forward between the LiDAR and the camera timestamps."""
    v = root / "v1.0-mini"
    v.mkdir(parents=True)
    tables: dict[str, list[dict[str, Any]]] = {n: [] for n in (
        "scene", "sample", "sample_data", "calibrated_sensor", "sensor", "ego_pose",
        "sample_annotation", "instance", "category",
    )}  # fmt: skip
    for ch, q, t in (("LIDAR_TOP", [1.0, 0, 0, 0], [0, 0, 1.8]), ("CAM_FRONT", Q_FRONT, [1, 0, 1.8]),
                     ("CAM_FRONT_LEFT", Q_LEFT, [0, 1, 1.8])):
        tables["sensor"].append({"token": f"s_{ch}", "channel": ch, "modality": "lidar" if ch[0] == "L" else "camera"})
        tables["calibrated_sensor"].append({"token": f"cs_{ch}", "sensor_token": f"s_{ch}", "translation": t,
                                            "rotation": q, "camera_intrinsic": [] if ch[0] == "L" else K})
    for c in CATEGORIES:
        tables["category"].append({"token": f"c_{c}", "name": c, "description": ""})
    image = np.full((48, 64, 3), 90, dtype=np.uint8)
    for scene, desc in (("scene-day", "Parked cars, pedestrian"), ("scene-night", "NIGHT, rain")):
        tables["scene"].append({"token": scene, "name": scene, "description": desc,
                                "first_sample_token": f"sample_{scene}"})
        # keyframe k at timestamp 1000 + k; the table lists them last first (the reader sorts by time)
        for k in reversed(range(keyframes)):
            kf = scene + (f"_{k}" if k else "")  # keyframe 0 keeps the one-keyframe fake's names
            st = f"sample_{kf}"
            tables["sample"].append({"token": st, "timestamp": 1000 + k, "scene_token": scene, "prev": "", "next": ""})
            for ch in ("LIDAR_TOP", "CAM_FRONT", "CAM_FRONT_LEFT"):
                name = f"samples/{ch}/{kf}_{ch}." + ("pcd.bin" if ch[0] == "L" else "jpg")
                (root / name).parent.mkdir(parents=True, exist_ok=True)
                if ch[0] == "L":
                    FAKE_POINTS.tofile(root / name)
                else:
                    cv2.imwrite(str(root / name), image)
                sd = f"sd_{kf}_{ch}"
                shift = 0.0 if ch[0] == "L" else 1.0
                tables["ego_pose"].append({"token": sd, "timestamp": 1000 + k, "rotation": Q_EGO,
                                           "translation": [100.0, 50.0 + shift, 0.0]})
                tables["sample_data"].append({
                    "token": sd, "sample_token": st, "ego_pose_token": sd, "calibrated_sensor_token": f"cs_{ch}",
                    "timestamp": 1000 + k, "fileformat": "pcd" if ch[0] == "L" else "jpg", "is_key_frame": True,
                    "height": 0 if ch[0] == "L" else 48, "width": 0 if ch[0] == "L" else 64, "filename": name,
                    "prev": "", "next": "",
                })  # fmt: skip
            for tok, cat, c, wlh, yaw, attrs, n in FAKE_BOXES:
                key = f"{kf}_{tok}"
                tables["instance"].append({"token": f"i_{key}", "category_token": f"c_{cat}"})
                tables["sample_annotation"].append({
                    "token": key, "sample_token": st, "instance_token": f"i_{key}",
                    "attribute_tokens": attrs, "translation": _to_global(*c), "size": list(wlh),
                    "rotation": _yaw_q(yaw + 90), "num_lidar_pts": n,
                })  # fmt: skip
    if attribute:
        tables["attribute"] = [{"token": "a_rider", "name": "cycle.with_rider"},
                               {"token": "a_norider", "name": "cycle.without_rider"}]
    for name, records in tables.items():
        (v / f"{name}.json").write_text(json.dumps(records))
    return root


@pytest.fixture
def fake(tmp_path: Path) -> Path:
    return _write_fake(tmp_path / "nuscenes")


CAMS = ("CAM_FRONT", "CAM_FRONT_LEFT")


def test_fake_points_pixels_and_layers(fake: Path) -> None:
    r = NuScenesReader(fake, cameras=CAMS)
    assert len(r) == 2 and r.frame_ids == ["sample_scene-day/CAM_FRONT", "sample_scene-day/CAM_FRONT_LEFT"]
    s = r[0]
    # F = LiDAR frame here (camera looks along ego x, no LiDAR rotation)
    assert torch.allclose(s.points, torch.tensor([[10.0, 0, 0, 100 / 255], [10, 2, 0, 1], [10, 0, -1, 0]]))
    assert s.layer.tolist() == [26, 0, 31] and s.num_layers == NUM_LAYERS == 32
    assert dict(s.dropped) == {"nonfinite": 1, "outside_image": 3}
    uv, depth = project(s.points, s.lidar_to_image)
    # camera 1 m ahead of the LiDAR's x, and the ego moved 1 m forward: depth 10 - 1 - 1 = 8
    assert torch.allclose(uv, torch.tensor([[32.0, 24.0], [32 - 50 * 2 / 8, 24], [32, 24 + 50 / 8]]), atol=1e-5)
    assert torch.allclose(depth, torch.full((3,), 8.0))
    assert s.lidar_to_image.dtype == torch.float64 and s.image.shape == (48, 64, 3)
    assert s.info.dataset == "nuscenes" and s.info.camera == "CAM_FRONT" and s.info.image_size == (48, 64)
    assert s.info.files["lidar"].endswith("scene-day_LIDAR_TOP.pcd.bin")
    assert s.info.files["image"].endswith("scene-day_CAM_FRONT.jpg")
    calib = s.info.calib
    assert torch.allclose(calib.intrinsic @ calib.f_to_camera[:3], s.lidar_to_image)
    # F origin = LiDAR at ego (0, 0, 1.8), ego at global (100, 50, 0) with yaw 90 deg
    assert torch.allclose(transform_points(calib.f_to_global, torch.zeros(1, 3)),
                          torch.tensor([[100.0, 50.0, 1.8]], dtype=torch.float64))


def test_fake_left_camera_frame(fake: Path) -> None:
    s = NuScenesReader(fake, cameras=CAMS)[1]
    # the left camera looks along ego +y: F x = ego y, F y = -ego x; LiDAR point (0, 10, 0) -> F (10, 0, 0)
    assert torch.allclose(s.points, torch.tensor([[10.0, 0, 0, 50 / 255]]), atol=1e-6)
    assert s.layer.tolist() == [21]
    assert dict(s.dropped) == {"nonfinite": 1, "outside_image": 5}
    uv, depth = project(s.points, s.lidar_to_image)
    # ego moved 1 m along ego x: point at ego_cam (-1, 10); camera at (0, 1): x_cam = -1, depth 9
    assert torch.allclose(uv, torch.tensor([[32 - 50 / 9, 24.0]]), atol=1e-5)
    assert torch.allclose(depth, torch.tensor([9.0]))


def test_fake_boxes_in_frame_with_attributes(fake: Path) -> None:
    r = NuScenesReader(fake, cameras=CAMS)
    b = r[0].boxes
    assert b.names == ("vehicle.car", "human.pedestrian.adult", "vehicle.bicycle", "vehicle.bicycle",
                       "vehicle.motorcycle", "movable_object.barrier")  # "behind", "left_ped" not in view
    assert b.label.tolist() == [0, 1, 2, IGNORE, IGNORE, IGNORE]
    assert torch.allclose(b.center[:2], torch.tensor([[11.0, 0, 0], [10, -2, 0]]), atol=1e-5)
    assert torch.allclose(b.size[1], torch.tensor([0.8, 0.6, 1.7]))  # (w, l, h) -> (l, w, h)
    assert torch.allclose(b.yaw[:2], torch.tensor([0.0, math.radians(30)]), atol=1e-6)
    # 2 m cube, centre 11 - 1 (camera) - 1 (ego motion) = 9 m deep: faces at depth 8 and 10, near face rules
    assert torch.allclose(b.box2d[0], torch.tensor([32 - 50 / 8, 24 - 50 / 8, 32 + 50 / 8, 24 + 50 / 8]), atol=1e-4)
    left = r[1].boxes
    assert left.names == ("human.pedestrian.adult",) and left.label.tolist() == [1]
    assert torch.allclose(left.center, torch.tensor([[8.0, 0, 0]]), atol=1e-5)
    assert r.box_counts == {"few_lidar_points": 0, "unknown_rider": 0}
    assert r[0].dropped_boxes == {"few_lidar_points": 0, "unknown_rider": 0}


def test_class_map_without_attribute_table(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    root = _write_fake(tmp_path / "ns", attribute=False)
    with caplog.at_level(logging.WARNING, logger="ragno.data.nuscenes"):
        r = NuScenesReader(root, cameras=CAMS)
    warnings = [m for m in caplog.messages if "attribute" in m]
    assert len(warnings) == 1 and "2 bicycle" in warnings[0]
    assert r.box_counts["unknown_rider"] == 2  # both bicycles of the (day) keyframe
    assert r[0].boxes.label.tolist() == [0, 1, IGNORE, IGNORE, IGNORE, IGNORE]
    assert r[0].dropped_boxes == {"few_lidar_points": 0, "unknown_rider": 2}
    assert r[1].dropped_boxes == {"few_lidar_points": 0, "unknown_rider": 0}  # no bicycle in the left view


def test_classes_subset_and_min_lidar_points(fake: Path) -> None:
    r = NuScenesReader(fake, cameras=("CAM_FRONT",), classes=("Pedestrian", "Car"), min_lidar_points=1)
    b = r[0].boxes
    assert "movable_object.barrier" not in b.names  # 0 LiDAR points
    assert r.box_counts["few_lidar_points"] == 1
    assert r[0].dropped_boxes == {"few_lidar_points": 1, "unknown_rider": 0}
    assert b.label.tolist() == [1, 0, IGNORE, IGNORE, IGNORE]
    with pytest.raises(ConfigError, match="classes"):
        NuScenesReader(fake, classes=("Car", "Van"))


def test_category_class() -> None:
    assert category_class("vehicle.car", None) == "Car"
    assert category_class("human.pedestrian.construction_worker", None) == "Pedestrian"
    assert category_class("vehicle.bicycle", ["cycle.with_rider"]) == "Cyclist"
    assert category_class("vehicle.bicycle", ["cycle.without_rider"]) is None
    assert category_class("vehicle.bicycle", None) is None
    assert category_class("vehicle.motorcycle", ["cycle.with_rider"]) is None
    assert category_class("vehicle.truck", []) is None


def test_night_scene_filtered_and_scene_choice(fake: Path) -> None:
    assert [f.split("/")[0] for f in NuScenesReader(fake, cameras=CAMS).frame_ids] == ["sample_scene-day"] * 2
    all_ids = NuScenesReader(fake, cameras=("CAM_FRONT",), day_only=False).frame_ids
    assert all_ids == ["sample_scene-day/CAM_FRONT", "sample_scene-night/CAM_FRONT"]
    night = NuScenesReader(fake, cameras=("CAM_FRONT",), day_only=False, scenes=["scene-night"])
    assert night.frame_ids == ["sample_scene-night/CAM_FRONT"]
    assert len(NuScenesReader(fake, scenes=["scene-night"], cameras=CAMS)) == 0
    with pytest.raises(DataError, match="scene-0001"):
        NuScenesReader(fake, scenes=["scene-0001"])


def test_splits_inside_a_scene_by_keyframe_range_and_token(tmp_path: Path) -> None:
    root = _write_fake(tmp_path / "nuscenes", keyframes=5)
    ids = lambda sel, **kw: [f.split("/")[0] for f in NuScenesReader(root, cameras=("CAM_FRONT",), scenes=sel, **kw).frame_ids]
    day = [f"sample_scene-day{'_' + str(k) if k else ''}" for k in range(5)]
    assert ids(None) == day  # time order, whatever the table's order
    assert ids(["scene-day:0-2"]) == day[:3]
    assert ids("scene-day:3-") == day[3:]
    assert ids(["scene-day:4", "scene-day:1"]) == [day[1], day[4]]  # keyframe order, not entry order
    # the two splits of a scene are disjoint and cover it
    train, val = ids(["scene-day:0-2"]), ids(["scene-day:3-4"])
    assert not set(train) & set(val) and sorted(train + val) == sorted(day)
    # a token (32 hexadecimal digits) selects its keyframe, in its scene's place
    tables = root / "v1.0-mini"
    token = "0123456789abcdef0123456789abcdef"
    for name in ("sample", "sample_data", "sample_annotation"):
        text = (tables / f"{name}.json").read_text().replace('"sample_scene-day_2"', f'"{token}"')
        (tables / f"{name}.json").write_text(text)
    assert ids([token]) == [token]
    assert ids(f"scene-day:0-1,{token}") == [day[0], day[1], token]
    # the boxes of a selected keyframe come with it
    assert len(NuScenesReader(root, cameras=("CAM_FRONT",), scenes="scene-day:4")[0].boxes) > 0
    # night scenes stay out unless day_only is off
    assert ids(["scene-night:0-1"]) == [] and len(ids(["scene-night:0-1"], day_only=False)) == 2


@pytest.mark.parametrize(("entry", "error", "message"), [
    ("scene-day:0-9", DataError, "reaches past the scene's 5 keyframes"),
    ("scene-day:3-1", ConfigError, "ends before it starts"),
    ("scene-day:a-b", ConfigError, "FIRST-LAST"),
    (":0-2", ConfigError, "scene name"),
    ("ffffffffffffffffffffffffffffffff", DataError, "sample token ffff"),
    ("scene-0001:0-2", DataError, "scene-0001"),
])
def test_bad_split_entry_names_it(tmp_path: Path, entry: str, error: type[Exception], message: str) -> None:
    root = _write_fake(tmp_path / "nuscenes", keyframes=5)
    with pytest.raises(error, match=re.escape(message)):
        NuScenesReader(root, cameras=("CAM_FRONT",), scenes=[entry])


@pytest.mark.parametrize("table", ["scene", "sample", "sample_data", "calibrated_sensor", "sensor", "ego_pose",
                                   "sample_annotation", "instance", "category"])
def test_missing_table_names_the_file(fake: Path, table: str) -> None:
    (fake / "v1.0-mini" / f"{table}.json").unlink()
    with pytest.raises(DataError, match=f"{table}.json"):
        NuScenesReader(fake, cameras=CAMS)


def test_bad_inputs(fake: Path) -> None:
    with pytest.raises(DataError, match="v1.0-trainval"):
        NuScenesReader(fake, version="v1.0-trainval")
    with pytest.raises(DataError, match="CAM_BACK"):
        NuScenesReader(fake, cameras=("CAM_FRONT", "CAM_BACK"))
    (fake / "v1.0-mini" / "ego_pose.json").write_text("{not json")
    with pytest.raises(DataError, match="ego_pose.json"):
        NuScenesReader(fake, cameras=CAMS)


def test_bad_ring_and_truncated_file(fake: Path) -> None:
    r = NuScenesReader(fake, cameras=CAMS)
    lidar = fake / "samples/LIDAR_TOP/scene-day_LIDAR_TOP.pcd.bin"
    bad = FAKE_POINTS.copy()
    bad[0, 4] = 32
    bad.tofile(lidar)
    with pytest.raises(DataError, match="ring"):
        r[0]
    lidar.write_bytes(lidar.read_bytes()[:-4])
    with pytest.raises(DataError, match="LIDAR_TOP.pcd.bin"):
        r[0]
    with pytest.raises(IndexError):
        r[2]


def test_clipped_box2d_hand_cases() -> None:
    def cube(x: tuple[float, float], y: tuple[float, float], z: tuple[float, float]) -> torch.Tensor:
        c = box_corners(torch.tensor([[sum(x) / 2, sum(y) / 2, sum(z) / 2]]),
                        torch.tensor([[x[1] - x[0], y[1] - y[0], z[1] - z[0]]]), torch.zeros(1))
        return c.to(torch.float64)

    k = torch.tensor(K, dtype=torch.float64)
    corners = torch.cat([
        cube((-1, 1), (-1, 1), (4, 6)),  # in front: near face at depth 4
        cube((-1, 1), (-1, 1), (-1, 3)),  # through the camera plane: clipped at depth 0.1 -> whole image
        cube((-1, 1), (-1, 1), (-3, -1)),  # behind
        cube((10, 12), (-1, 1), (4, 6)),  # in front, right of the image
    ])  # fmt: skip
    box2d, visible = clipped_box2d(corners, k, (48, 64))
    assert visible.tolist() == [True, True, False, False]
    assert torch.allclose(box2d[0], torch.tensor([32 - 12.5, 24 - 12.5, 32 + 12.5, 24 + 12.5], dtype=torch.float64))
    assert torch.equal(box2d[1], torch.tensor([0.0, 0.0, 64.0, 48.0], dtype=torch.float64))
    assert box2d[2:].isnan().all()


# ----------------------------------------------------------------------------- real data


def _real_folders() -> list[Path]:
    base = os.environ.get("RAGNO_REAL_DATA")
    if not base:
        pytest.skip("RAGNO_REAL_DATA is not set")
    folders = sorted(p.parent for p in (Path(base) / "nuscenes").glob("*/sample.json"))
    if not folders:
        pytest.skip(f"no nuScenes tables under {base}/nuscenes")
    return folders


def _tables(folder: Path) -> dict[str, dict[str, dict[str, Any]]]:
    out = {}
    for name in ("scene", "sample", "sample_data", "calibrated_sensor", "sensor", "ego_pose", "sample_annotation",
                 "instance", "category"):
        out[name] = {r["token"]: r for r in json.loads((folder / f"{name}.json").read_text())}
    return out


def _pose(rec: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    return Quaternion(rec["rotation"]).rotation_matrix, np.asarray(rec["translation"], dtype=np.float64)


class _Reference:
    """Independent pyquaternion/numpy chain of one (keyframe, camera)."""

    def __init__(self, t: dict[str, dict[str, dict[str, Any]]], root: Path, sample: str, cam: str) -> None:
        views = {}
        for sd in t["sample_data"].values():
            cs = t["calibrated_sensor"][sd["calibrated_sensor_token"]]
            ch = t["sensor"][cs["sensor_token"]]["channel"]
            if sd["sample_token"] == sample and sd["is_key_frame"] and ch in ("LIDAR_TOP", cam):
                views[ch] = (sd, cs, t["ego_pose"][sd["ego_pose_token"]])
        (sd_l, cs_l, ep_l), (sd_c, cs_c, ep_c) = views["LIDAR_TOP"], views[cam]
        self.lidar_file, self.hw = root / sd_l["filename"], (sd_c["height"], sd_c["width"])
        self.K = np.asarray(cs_c["camera_intrinsic"])
        self.Rl, self.tl = _pose(cs_l)
        self.Rel, self.tel = _pose(ep_l)
        self.Rec, self.tec = _pose(ep_c)
        self.Rc, self.tc = _pose(cs_c)
        # camera optical axis in the ego frame at the LiDAR's time -> F's yaw
        axis = self.Rel.T @ self.Rec @ self.Rc @ np.array([0.0, 0, 1])
        psi = math.atan2(axis[1], axis[0])
        self.Rf = np.array([[math.cos(psi), -math.sin(psi), 0], [math.sin(psi), math.cos(psi), 0], [0, 0, 1]])

    def global_to_camera(self, g: np.ndarray) -> np.ndarray:
        e = (g - self.tec) @ self.Rec  # R^T (g - t), row vectors
        return (e - self.tc) @ self.Rc

    def lidar_to_global(self, p: np.ndarray) -> np.ndarray:
        return (p @ self.Rl.T + self.tl) @ self.Rel.T + self.tel

    def global_to_f(self, g: np.ndarray) -> np.ndarray:
        return ((g - self.tel) @ self.Rel - self.tl) @ self.Rf

    def pixels(self, cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        h = cam @ self.K.T
        return h[..., :2] / h[..., 2:], cam[..., 2]


Real = list[tuple[Path, NuScenesReader, dict[str, dict[str, dict[str, Any]]], list[tuple[Sample, tuple[int, int]]]]]


@pytest.fixture(scope="module")
def real() -> Real:
    """Per table folder: the reader over every keyframe x camera, the raw tables, and each sample
    (read once; its image swapped for a 1x1 one to save memory) with its image (height, width)."""
    out = []
    for folder in _real_folders():
        t = _tables(folder)
        reader = NuScenesReader(folder.parent, version=folder.name, day_only=False)
        assert sorted(reader.frame_ids) == sorted(f"{s}/{c}" for s in t["sample"] for c in reader.cameras)
        samples = []
        for i in range(len(reader)):
            s = reader[i]
            assert s.image_hw == s.info.image_size
            samples.append((s.replace(image=torch.zeros(1, 1, 3, dtype=torch.uint8)), s.image_hw))
        out.append((folder, reader, t, samples))
    return out


def test_real_points_through_the_chain(real: Real) -> None:
    counts: dict[str, list[int]] = {}
    for folder, _, t, samples in real:
        for s, hw in samples:
            token, cam = s.info.frame_id.split("/")
            ref = _Reference(t, folder.parent, token, cam)
            raw = np.fromfile(ref.lidar_file, dtype=np.float32).reshape(-1, 5)
            assert np.isfinite(raw).all()
            ring = raw[:, 4]
            assert set(np.unique(ring).tolist()) <= set(range(32))
            # our selection, from our own F points; then everything checked against the reference
            xyz_f = transform_points(s.info.calib.lidar_to_f, torch.from_numpy(raw[:, :3])).to(torch.float32)
            uv_all, d_all = project(xyz_f, s.lidar_to_image)
            mask = in_image(uv_all, d_all, hw).numpy()
            assert torch.equal(s.points[:, :3], xyz_f[mask])
            assert torch.allclose(s.points[:, 3], torch.from_numpy(raw[mask, 3] / 255.0))
            assert s.layer.tolist() == (31 - ring[mask].astype(np.int64)).tolist()
            assert 0 <= int(s.layer.min()) and int(s.layer.max()) <= 31 and s.num_layers == 32
            assert s.dropped == {"nonfinite": 0, "outside_image": len(raw) - int(mask.sum())}

            g = ref.lidar_to_global(raw[:, :3].astype(np.float64))
            ref_uv, ref_d = ref.pixels(ref.global_to_camera(g))
            h, w = ref.hw
            assert hw == ref.hw
            u, v = ref_uv[:, 0], ref_uv[:, 1]
            ref_mask = (ref_d > 0.1) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
            edge_px = np.minimum(np.abs(ref_uv), np.abs(ref_uv - [w, h])).min(1)
            near_edge = (np.abs(ref_d - 0.1) < 1e-6) | (edge_px < 1e-3)
            assert ((mask != ref_mask) & ~near_edge).sum() == 0
            uv, depth = project(s.points, s.lidar_to_image)
            assert np.abs(uv.numpy() - ref_uv[mask]).max() < 1e-3
            assert np.abs(depth.numpy() - ref_d[mask]).max() < 1e-4
            assert np.abs(s.points[:, :3].numpy() - ref.global_to_f(g[mask])).max() < 1e-4
            assert bool(in_image(uv, depth, hw).all())
            counts.setdefault(cam, []).append(len(s.points))
    print("points per camera sample:", {c: (min(v), round(sum(v) / len(v)), max(v)) for c, v in counts.items()})


def test_real_frame_axes(real: Real) -> None:
    for folder, reader, t, _ in real:
        for i in range(len(reader)):
            calib = reader.calibration(i)[0]
            token, cam = reader.frame_ids[i].split("/")
            ref = _Reference(t, folder.parent, token, cam)
            # F's axes in the ego frame at the LiDAR's time: z = ego z, x horizontal
            f_in_ego = ref.Rel.T @ calib.f_to_global[:3, :3].numpy()
            assert np.allclose(f_in_ego[:, 2], [0, 0, 1], atol=1e-12) and abs(f_in_ego[2, 0]) < 1e-12
            # the principal ray (image centre through the principal point) has y = 0 and x > 0 in F
            cam_to_f = np.linalg.inv(calib.f_to_camera.numpy())[:3, :3]
            ray = cam_to_f @ np.linalg.solve(ref.K, [ref.K[0, 2], ref.K[1, 2], 1.0])
            assert abs(ray[1]) < 1e-9 * abs(ray[0]) and ray[0] > 0
            # the principal column's rays (top and bottom rows) stay within a degree of F's xz plane
            for v in (0.0, ref.hw[0]):
                ray = cam_to_f @ np.linalg.solve(ref.K, [ref.K[0, 2], v, 1.0])
                assert abs(ray[1] / ray[0]) < math.tan(math.radians(1.0))


def test_real_layer_convention(real: Real) -> None:
    # ring 0 is the lowest laser: median elevation of real returns (> 2 m) rises with the ring index
    for folder, _, t, _ in real:
        for sd in t["sample_data"].values():
            if not sd["filename"].endswith(".pcd.bin"):
                continue
            raw = np.fromfile(folder.parent / sd["filename"], dtype=np.float32).reshape(-1, 5)
            far = np.linalg.norm(raw[:, :3], axis=1) > 2.0
            el = np.degrees(np.arctan2(raw[far, 2], np.hypot(raw[far, 0], raw[far, 1])))
            ring = raw[far, 4].astype(int)
            med = [np.median(el[ring == k]) for k in range(32) if (ring == k).sum() > 50]
            assert len(med) >= 20 and np.all(np.diff(med) > 0)
            assert med[0] < -25


def test_real_boxes(real: Real) -> None:
    signs = np.array([[1, 1, -1], [-1, 1, -1], [-1, -1, -1], [1, -1, -1], [1, 1, 1], [-1, 1, 1], [-1, -1, 1],
                      [1, -1, 1]], dtype=np.float64)
    total = 0
    for folder, _, t, samples in real:
        for s, _ in samples:
            token, cam = s.info.frame_id.split("/")
            ref = _Reference(t, folder.parent, token, cam)
            anns = [a for a in t["sample_annotation"].values() if a["sample_token"] == token]
            c_g = np.array([a["translation"] for a in anns])
            corners_g = np.stack([  # pyquaternion box corners, box x axis = length
                (signs * np.array(a["size"])[[1, 0, 2]] / 2) @ Quaternion(a["rotation"]).rotation_matrix.T
                + np.array(a["translation"]) for a in anns])
            c_f = ref.global_to_f(c_g)
            k_f = ref.global_to_f(corners_g)
            c_uv, c_d = ref.pixels(ref.global_to_camera(c_g))
            k_uv, k_d = ref.pixels(ref.global_to_camera(corners_g))
            h, w = ref.hw
            # match each of our boxes to its annotation by centre
            dist = np.linalg.norm(s.boxes.center.numpy()[:, None] - c_f[None], axis=2)
            match = dist.argmin(1) if len(s.boxes) else np.zeros(0, dtype=int)
            assert (dist[np.arange(len(match)), match] < 1e-4).all() and len(set(match.tolist())) == len(match)
            ours = set(match.tolist())
            # our choice: kept when the near-plane-clipped projection overlaps the image
            centre_in = (c_d > 0.1) & (c_uv[:, 0] >= 0) & (c_uv[:, 0] < w) & (c_uv[:, 1] >= 0) & (c_uv[:, 1] < h)
            assert set(np.nonzero(centre_in)[0].tolist()) <= ours
            front = (k_d > 0.1).all(1)
            lo, hi = k_uv.min(1), k_uv.max(1)
            overlap = front & (hi[:, 0] > 0) & (lo[:, 0] < w) & (hi[:, 1] > 0) & (lo[:, 1] < h)
            assert set(np.nonzero(overlap)[0].tolist()) <= ours
            assert not ours & set(np.nonzero((k_d <= 0.1).all(1) | (front & ~overlap))[0].tolist())
            tilt = math.acos(min(1.0, (ref.Rel @ ref.Rf)[2, 2]))  # F's z vs the global z (boxes are yaw-only there)
            for j, a in enumerate(match.tolist()):
                ann = anns[a]
                l, wd, ht = np.array(ann["size"])[[1, 0, 2]]
                assert np.allclose(s.boxes.size[j].numpy(), [l, wd, ht], atol=1e-6)
                ours_k = box_corners(s.boxes.center[j : j + 1], s.boxes.size[j : j + 1], s.boxes.yaw[j : j + 1])[0]
                bound = 2 * tilt * math.hypot(l, wd, ht) / 2 + 1e-4
                assert np.abs(ours_k.numpy() - k_f[a]).max() < bound
                heading = k_f[a][0] - k_f[a][1]  # front-left minus rear-left corner: along the length
                yaw_err = math.remainder(float(s.boxes.yaw[j]) - math.atan2(heading[1], heading[0]), 2 * math.pi)
                assert abs(yaw_err) < 1e-4
                if front[a]:
                    box2d = np.concatenate([np.clip(lo[a], 0, [w, h]), np.clip(hi[a], 0, [w, h])])
                    assert np.abs(s.boxes.box2d[j].numpy() - box2d).max() < 1e-3
                name = t["category"][t["instance"][ann["instance_token"]]["category_token"]]["name"]
                label = 0 if name == "vehicle.car" else 1 if name.startswith("human.pedestrian.") else IGNORE
                assert s.boxes.names[j] == name
                if name != "vehicle.bicycle" or not (folder / "attribute.json").exists():
                    assert int(s.boxes.label[j]) == label
            if not (folder / "attribute.json").exists():
                assert s.dropped_boxes["unknown_rider"] == s.boxes.names.count("vehicle.bicycle")
            total += len(s.boxes)
    assert total > 0

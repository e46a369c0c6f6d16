"""KITTI reader: calibration, labels, frame conversion, bad input, and every real frame."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from test_layers import expected_rows, synthetic_scan

from ragno.data.kitti import (
    KittiObject,
    KittiReader,
    camera_to_lidar_boxes,
    format_label_line,
    lidar_to_camera_boxes,
    normalize_angle,
    objects_to_boxes,
    parse_calib,
    parse_label_file,
)
from ragno.errors import ConfigError, DataError
from ragno.geometry import box_corners, project
from ragno.structures import IGNORE

from factories import is_full_scan, laser_rows_error, load_scan, write_camera_view_kitti, write_split_file

# A hand-made calibration: R0_rect = I, Tr_velo_to_cam = the axis permutation (cam x = -lidar y,
# cam y = -lidar z, cam z = lidar x) plus a translation t, simple pinhole P2 / P3.
T = (0.0, -0.08, -0.27)
P2 = [[700.0, 0.0, 600.0, 45.0], [0.0, 700.0, 180.0, 0.5], [0.0, 0.0, 1.0, 0.005]]
P3 = [[700.0, 0.0, 600.0, -330.0], [0.0, 700.0, 180.0, 2.0], [0.0, 0.0, 1.0, 0.003]]
TR = [[0.0, -1.0, 0.0, T[0]], [0.0, 0.0, -1.0, T[1]], [1.0, 0.0, 0.0, T[2]]]
R0 = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]


def _row(key: str, m: list[list[float]]) -> str:
    return f"{key}: " + " ".join(f"{v:.12e}" for r in m for v in r)


def calib_text(drop: str | None = None, short: str | None = None) -> str:
    mats = {"P0": P2, "P1": P2, "P2": P2, "P3": P3, "R0_rect": R0, "Tr_velo_to_cam": TR, "Tr_imu_to_velo": TR}
    lines = []
    for key, m in mats.items():
        if key == drop:
            continue
        line = _row(key, m)
        lines.append(line.rsplit(" ", 1)[0] if key == short else line)
    return "\n".join(lines) + "\n\n"


LABELS = """Car 0.00 0 -1.58 587.01 173.33 614.12 200.12 1.50 1.60 3.90 1.00 1.50 10.00 0.30
Van 0.50 1 1.00 10.00 20.00 30.00 40.00 2.00 1.80 4.50 -3.00 1.70 20.00 -3.00
Pedestrian 0.00 2 0.10 500.00 150.00 520.00 200.00 1.80 0.60 0.80 2.00 1.60 15.00 -1.57

Cyclist 0.00 0 0.10 600.00 150.00 620.00 200.00 1.70 0.60 1.80 -2.00 1.60 12.00 1.57
Truck 0.00 0 0.00 1.00 2.00 3.00 4.00 3.00 2.50 10.00 5.00 1.80 40.00 0.00
Misc 0.00 0 0.00 1.00 2.00 3.00 4.00 1.00 1.00 1.00 5.00 1.80 30.00 0.00
Person_sitting 0.00 0 0.00 1.00 2.00 3.00 4.00 1.00 0.60 0.80 1.00 1.60 8.00 0.00
Zeppelin 0.00 3 0.00 1.00 2.00 3.00 4.00 1.00 1.00 1.00 1.00 1.60 9.00 0.00
DontCare -1 -1 -10 503.89 169.71 590.61 190.13 -1 -1 -1 -1000 -1000 -1000 -10
"""


def write_frame(
    root: Path,
    frame_id: str,
    subset: str = "training",
    size: tuple[int, int] = (375, 1242),
    points: torch.Tensor | None = None,
    labels: str | None = LABELS,
    calib: str | None = None,
) -> None:
    d = root / subset
    for sub in ("velodyne", "image_2", "calib") + (("label_2",) if labels is not None else ()):
        (d / sub).mkdir(parents=True, exist_ok=True)
    pts = synthetic_scan(20) if points is None else points
    pts.numpy().astype(np.float32).tofile(d / "velodyne" / f"{frame_id}.bin")
    img = np.zeros((*size, 3), dtype=np.uint8)
    img[:, :, 2] = 200  # red in BGR, so the RGB image has channel 0 = 200
    cv2.imwrite(str(d / "image_2" / f"{frame_id}.png"), img)
    (d / "calib" / f"{frame_id}.txt").write_text(calib_text() if calib is None else calib)
    if labels is not None:
        (d / "label_2" / f"{frame_id}.txt").write_text(labels)


def write_split(root: Path, name: str, ids: list[str]) -> None:
    (root / "ImageSets").mkdir(parents=True, exist_ok=True)
    (root / "ImageSets" / f"{name}.txt").write_text("\n".join(ids) + "\n\n")


@pytest.fixture
def kitti(tmp_path: Path) -> Path:
    write_frame(tmp_path, "000000")
    write_frame(tmp_path, "000007", size=(370, 1224))
    write_split(tmp_path, "train", ["000000", "", "000007"])
    return tmp_path


# --- calibration -------------------------------------------------------------------------------


def test_parse_calib(tmp_path):
    path = tmp_path / "c.txt"
    path.write_text(calib_text())
    c = parse_calib(path)
    assert c.P2.dtype == torch.float64 and c.P2.shape == (3, 4) and c.R0_rect.shape == (3, 3)
    assert torch.equal(c.P3, torch.tensor(P3, dtype=torch.float64))
    assert torch.equal(c.Tr_imu_to_velo, torch.tensor(TR, dtype=torch.float64))
    # LiDAR (10, 1, 0.5) -> camera (-1, -0.58, 9.73) -> P2: (700 * -1 + 600 * 9.73 + 45, ...).
    x = torch.tensor([10.0, 1.0, 0.5, 1.0], dtype=torch.float64)
    assert torch.allclose(c.velo_to_rect @ x, torch.tensor([-1.0, -0.58, 9.73, 1.0], dtype=torch.float64))
    h = c.lidar_to_image("image_2") @ x
    f64 = dict(dtype=torch.float64)
    assert torch.allclose(h, torch.tensor([-700 + 600 * 9.73 + 45, 700 * -0.58 + 180 * 9.73 + 0.5, 9.735], **f64))
    h3 = c.lidar_to_image("image_3") @ x
    assert torch.allclose(h3, torch.tensor([-700 + 600 * 9.73 - 330, 700 * -0.58 + 180 * 9.73 + 2.0, 9.733], **f64))
    assert torch.allclose(c.rect_to_velo @ c.velo_to_rect, torch.eye(4, dtype=torch.float64))


@pytest.mark.parametrize("key", ["P2", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo"])
def test_calib_missing_key(tmp_path, key):
    path = tmp_path / "c.txt"
    path.write_text(calib_text(drop=key))
    with pytest.raises(DataError, match=rf"c\.txt: calibration key '{key}' is missing"):
        parse_calib(path)


def test_calib_wrong_count_and_garbage(tmp_path):
    path = tmp_path / "c.txt"
    path.write_text(calib_text(short="R0_rect"))
    with pytest.raises(DataError, match=r"c\.txt: calibration key 'R0_rect' has 8 values, expected 9"):
        parse_calib(path)
    path.write_text(calib_text().replace("P1: 7", "P1: x"))
    with pytest.raises(DataError, match="'P1' has a value that is not a number"):
        parse_calib(path)
    path.write_text("no colon here\n")
    with pytest.raises(DataError, match=r"c\.txt:1: calibration line has no 'KEY:'"):
        parse_calib(path)
    with pytest.raises(DataError, match="calibration file not found"):
        parse_calib(tmp_path / "nope.txt")


# --- labels ------------------------------------------------------------------------------------


def test_parse_label_file_every_field(tmp_path):
    path = tmp_path / "l.txt"
    path.write_text(LABELS + "Car 0.00 0 0.00 1.00 2.00 3.00 4.00 1.00 1.00 1.00 1.00 1.60 9.00 0.00 0.87\n")
    objs = parse_label_file(path)
    assert len(objs) == 10  # the empty line is skipped
    car = objs[0]
    bbox = (587.01, 173.33, 614.12, 200.12)
    assert car == KittiObject("Car", 0.0, 0, -1.58, bbox, 1.5, 1.6, 3.9, (1.0, 1.5, 10.0), 0.3)
    assert objs[1].truncated == 0.5 and objs[1].occluded == 1 and objs[-1].score == 0.87
    assert objs[-2].type == "DontCare" and objs[-2].occluded == -1


@pytest.mark.parametrize(
    "line,why",
    [
        ("Car 0.00 0 -1.58 587.01 173.33 614.12 200.12 1.50 1.60 3.90 1.00 1.50 10.00", "14 fields"),
        ("Car 0.00 zero -1.58 587.01 173.33 614.12 200.12 1.50 1.60 3.90 1.00 1.50 10.00 0.30", "could not convert"),
        ("Car 0.00 0.5 -1.58 587.01 173.33 614.12 200.12 1.50 1.60 3.90 1.00 1.50 10.00 0.30", "not an integer"),
        ("Car 0.00 inf -1.58 587.01 173.33 614.12 200.12 1.50 1.60 3.90 1.00 1.50 10.00 0.30", "not an integer"),
    ],
)
def test_malformed_label_line(tmp_path, line, why):
    path = tmp_path / "l.txt"
    path.write_text(LABELS.splitlines()[0] + "\n\n" + line + "\n")
    with pytest.raises(DataError, match=rf"l\.txt:3: malformed label line .*{why}"):
        parse_label_file(path)


def test_format_label_line_round_trips(tmp_path):
    path = tmp_path / "l.txt"
    path.write_text(LABELS)
    objs = parse_label_file(path)
    assert format_label_line(objs[0]) == LABELS.splitlines()[0]
    assert format_label_line(objs[-1]) == (
        "DontCare -1.00 -1 -10.00 503.89 169.71 590.61 190.13 -1.00 -1.00 -1.00 -1000.00 -1000.00 -1000.00 -10.00"
    )
    scored = KittiObject("Car", 0.0, 0, 0.123456, (1, 2, 3, 4), 1.5, 1.6, 3.9, (1.0, 1.5, 10.0), 0.3, score=0.87654)
    path.write_text("\n".join(format_label_line(o) for o in [*objs, scored]))
    back = parse_label_file(path)
    assert back[:-1] == objs
    assert back[-1].alpha == 0.12 and back[-1].score == 0.8765


# --- camera <-> LiDAR boxes --------------------------------------------------------------------


def _calib(tmp_path: Path):
    path = tmp_path / "c.txt"
    path.write_text(calib_text())
    return parse_calib(path)


def test_label_to_lidar_by_hand(tmp_path):
    calib = _calib(tmp_path)
    # Car: location (1, 1.5, 10) bottom centre, h 1.5 -> geometric centre (1, 0.75, 10) in camera;
    # minus t = (1, 0.83, 10.27); LiDAR x = cam z, y = -cam x, z = -cam y -> (10.27, -1, -0.83).
    center, size, yaw = camera_to_lidar_boxes(
        torch.tensor([[1.0, 1.5, 10.0]]), torch.tensor([[1.5, 1.6, 3.9]]), torch.tensor([0.3]), calib
    )
    assert torch.allclose(center, torch.tensor([[10.27, -1.0, -0.83]]), atol=1e-6)
    assert torch.allclose(size, torch.tensor([[3.9, 1.6, 1.5]]))
    assert torch.allclose(yaw, torch.tensor([-0.3 - math.pi / 2]))
    # yaw = -rotation_y - pi/2 wrapped into [-pi, pi).
    _, _, yaw = camera_to_lidar_boxes(
        torch.zeros(4, 3),
        torch.ones(4, 3),
        torch.tensor([-math.pi / 2, math.pi / 2, -3.0, 0.0], dtype=torch.float64),
        calib,
    )
    assert torch.allclose(yaw, torch.tensor([0.0, -math.pi, 3.0 - math.pi / 2, -math.pi / 2]), atol=1e-6)


def test_camera_lidar_round_trip(tmp_path):
    g = torch.Generator().manual_seed(0)
    for calib in (_calib(tmp_path), parse_calib(_kitti_calib_file(tmp_path))):
        loc = torch.rand(50, 3, generator=g, dtype=torch.float64) * torch.tensor([40.0, 3.0, 60.0])
        loc[:, 0] -= 20.0
        dims = 0.5 + 4 * torch.rand(50, 3, generator=g, dtype=torch.float64)
        ry = (torch.rand(50, generator=g, dtype=torch.float64) * 2 - 1) * math.pi
        center, size, yaw = camera_to_lidar_boxes(loc, dims, ry, calib)
        loc2, dims2, ry2, alpha = lidar_to_camera_boxes(center, size, yaw, calib)
        assert torch.allclose(loc2, loc, atol=2e-5) and torch.allclose(dims2, dims, atol=1e-6)
        assert torch.allclose(normalize_angle(ry2 - ry), torch.zeros(50, dtype=torch.float64), atol=1e-6)
        assert torch.allclose(alpha, normalize_angle(ry2 - torch.atan2(loc2[:, 0], loc2[:, 2])))


def _kitti_calib_file(tmp_path: Path) -> Path:
    """Frame 000000's real calibration (numbers copied from KITTI) written to a file."""
    path = tmp_path / "real.txt"
    path.write_text(
        "P0: 707.0493 0 604.0814 0 0 707.0493 180.5066 0 0 0 1 0\n"
        "P1: 707.0493 0 604.0814 -379.7842 0 707.0493 180.5066 0 0 0 1 0\n"
        "P2: 707.0493 0 604.0814 45.75831 0 707.0493 180.5066 -0.3454157 0 0 1 0.004981016\n"
        "P3: 707.0493 0 604.0814 -334.1081 0 707.0493 180.5066 2.33066 0 0 1 0.003201153\n"
        "R0_rect: 0.9999128 0.01009263 -0.008511932 -0.01012729 0.9999406 -0.004037671 "
        "0.008470675 0.004123522 0.9999556\n"
        "Tr_velo_to_cam: 0.006927964 -0.9999722 -0.002757829 -0.02457729 -0.001162982 0.002749836 -0.9999955 "
        "-0.06127237 0.9999753 0.006931141 -0.001143899 -0.3321029\n"
        "Tr_imu_to_velo: 0.9999976 0.0007553071 -0.002035826 -0.8086759 -0.0007854027 0.9998898 -0.01482298 "
        "0.3195559 0.002024406 0.01482454 0.9998881 -0.7997231\n"
    )
    return path


def test_class_map_ignore_and_dontcare(tmp_path):
    calib = _calib(tmp_path)
    (tmp_path / "l.txt").write_text(LABELS)
    objs = parse_label_file(tmp_path / "l.txt")
    boxes, dontcare = objects_to_boxes(objs, calib)
    assert boxes.names == ("Car", "Van", "Pedestrian", "Cyclist", "Truck", "Misc", "Person_sitting", "Zeppelin")
    assert boxes.label.tolist() == [0, 0, 1, 2, IGNORE, IGNORE, IGNORE, IGNORE]
    assert torch.allclose(dontcare, torch.tensor([[503.89, 169.71, 590.61, 190.13]]))
    assert torch.allclose(boxes.box2d[0], torch.tensor([587.01, 173.33, 614.12, 200.12]))
    assert boxes.truncated[1] == 0.5 and boxes.occluded.tolist()[:3] == [0, 1, 2]
    assert (boxes.score == 1).all()
    # A custom map: Truck counts as Car, Van is ignored.
    boxes, _ = objects_to_boxes(objs, calib, class_map={"Car": "Car", "Truck": "Car"})
    assert boxes.label.tolist() == [0, IGNORE, IGNORE, IGNORE, 0, IGNORE, IGNORE, IGNORE]
    boxes, dontcare = objects_to_boxes([], calib)
    assert len(boxes) == 0 and dontcare.shape == (0, 4)


# --- the reader --------------------------------------------------------------------------------


def test_reader_reads_a_frame(kitti):
    r = KittiReader(kitti, "train")
    assert len(r) == 2 and r.frame_ids == ["000000", "000007"]
    s = r[0]
    assert s.points.shape == (64 * 20, 4) and s.points.dtype == torch.float32
    assert torch.equal(s.layer, expected_rows(20)) and s.num_layers == 64
    assert s.image.shape == (375, 1242, 3) and int(s.image[0, 0, 0]) == 200 and int(s.image[0, 0, 2]) == 0
    assert s.lidar_to_image.dtype == torch.float64
    assert torch.allclose(s.lidar_to_image, s.info.calib.lidar_to_image("image_2"))
    assert s.has_labels and len(s.boxes) == 8 and s.dontcare.shape == (1, 4)
    assert s.dropped == {"nonfinite": 0}
    assert s.info.dataset == "kitti" and s.info.frame_id == "000000" and s.info.camera == "image_2"
    assert s.info.image_size == (375, 1242) and set(s.info.files) == {"velodyne", "image", "calib", "label"}
    assert r[1].image_hw == (370, 1224) and r[1].info.image_size == (370, 1224)  # sizes vary
    with pytest.raises(IndexError):
        r[2]


def test_reader_drops_and_counts_nonfinite_points(kitti):
    pts = synthetic_scan(20)
    pts[5, 0] = float("nan")
    pts[100, 2] = float("inf")
    write_frame(kitti, "000000", points=pts)
    s = KittiReader(kitti, "train")[0]
    assert s.dropped["nonfinite"] == 2 and s.points.shape[0] == 64 * 20 - 2
    assert int(s.layer.max()) == 63


def test_reader_testing_subset_has_no_labels(kitti):
    write_frame(kitti, "000001", subset="testing", labels=None)
    write_split(kitti, "test", ["000001"])
    s = KittiReader(kitti, "test")[0]
    assert not s.has_labels and len(s.boxes) == 0 and s.dontcare.shape == (0, 4)
    assert "label" not in s.info.files and "testing" in s.info.files["velodyne"]


def test_reader_split_path_subset_and_camera(kitti, tmp_path):
    other = tmp_path / "mine.txt"
    other.write_text("000007\n")
    r = KittiReader(kitti, str(other))
    assert r.frame_ids == ["000007"] and r[0].image_hw == (370, 1224)
    (kitti / "training" / "image_3").mkdir()
    cv2.imwrite(str(kitti / "training" / "image_3" / "000007.png"), np.zeros((370, 1224, 3), np.uint8))
    s = KittiReader(kitti, str(other), camera="image_3")[0]
    assert torch.allclose(s.lidar_to_image, s.info.calib.lidar_to_image("image_3"))
    assert s.info.files["image"].endswith("image_3/000007.png")


def test_reader_layer_method_elevation_on_a_shuffled_scan(kitti):
    perm = torch.randperm(64 * 20, generator=torch.Generator().manual_seed(0))
    write_frame(kitti, "000000", points=synthetic_scan(20)[perm])
    assert torch.equal(KittiReader(kitti, "train")[0].layer, expected_rows(20)[perm])  # auto falls back
    with pytest.raises(DataError, match=r"000000\.bin: scan order gives"):
        KittiReader(kitti, "train", layer_method="order")[0]


def test_reader_bad_options(kitti):
    with pytest.raises(DataError, match="KITTI root folder not found"):
        KittiReader(kitti / "nope")
    with pytest.raises(DataError, match=r"ImageSets/val\.txt: KITTI split file not found"):
        KittiReader(kitti, "val")
    with pytest.raises(ConfigError, match="data.camera"):
        KittiReader(kitti, camera="image_9")
    with pytest.raises(ConfigError, match="data.layer_method"):
        KittiReader(kitti, layer_method="ring")
    with pytest.raises(ConfigError, match="data.class_map"):
        KittiReader(kitti, classes=("Car",))  # the default map also names Pedestrian and Cyclist
    assert KittiReader(kitti, classes=("Car",), class_map={"Car": "Car", "Van": "Car"})[0].boxes.label.tolist()[:3] == [
        0, 0, IGNORE,
    ]  # fmt: skip


@pytest.mark.parametrize(
    "breakage,message",
    [
        ("truncate_bin", r"000000\.bin: size .* not a multiple of 16"),
        ("missing_bin", r"000000\.bin: point file not found"),
        ("missing_image", r"000000\.png: image file not found"),
        ("garbage_image", r"000000\.png: cannot decode image"),
        ("missing_calib", r"calib/000000\.txt: calibration file not found"),
        ("calib_key", r"calib/000000\.txt: calibration key 'Tr_velo_to_cam' is missing"),
        ("missing_label", r"label_2/000000\.txt: label file not found"),
        ("bad_label", r"label_2/000000\.txt:2: malformed label line"),
    ],
)
def test_reader_bad_files(kitti, breakage, message):
    d = kitti / "training"
    if breakage == "truncate_bin":
        data = (d / "velodyne" / "000000.bin").read_bytes()
        (d / "velodyne" / "000000.bin").write_bytes(data[:-3])
    elif breakage == "missing_bin":
        (d / "velodyne" / "000000.bin").unlink()
    elif breakage == "missing_image":
        (d / "image_2" / "000000.png").unlink()
    elif breakage == "garbage_image":
        (d / "image_2" / "000000.png").write_bytes(b"not a png at all")
    elif breakage == "missing_calib":
        (d / "calib" / "000000.txt").unlink()
    elif breakage == "calib_key":
        (d / "calib" / "000000.txt").write_text(calib_text(drop="Tr_velo_to_cam"))
    elif breakage == "missing_label":
        (d / "label_2" / "000000.txt").unlink()
    elif breakage == "bad_label":
        (d / "label_2" / "000000.txt").write_text(LABELS.splitlines()[0] + "\nCar 1 2 3\n")
    r = KittiReader(kitti, "train")
    with pytest.raises(DataError, match=message):
        r[0]
    assert r[1].points.shape[0] > 0  # the other frame still reads


# --- every real KITTI frame --------------------------------------------------------------------


def real_readers(kitti_root: Path, tmp_path: Path) -> list[KittiReader]:
    """A reader over every frame found in each subset (not only those of the split files)."""
    readers = []
    for subset in ("training", "testing"):
        ids = sorted(p.stem for p in (kitti_root / subset / "velodyne").glob("*.bin"))
        if ids:
            split = tmp_path / f"all_{subset}.txt"
            split.write_text("\n".join(ids) + "\n")
            readers.append(KittiReader(kitti_root, str(split), subset=subset))
    assert readers, f"no KITTI frames under {kitti_root}"
    return readers


def _iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    lt, rb = torch.maximum(a[:, :2], b[:, :2]), torch.minimum(a[:, 2:], b[:, 2:])
    inter = (rb - lt).clamp(min=0).prod(1)
    area = lambda x: (x[:, 2:] - x[:, :2]).clamp(min=0).prod(1)  # noqa: E731
    return inter / (area(a) + area(b) - inter)


def test_every_real_frame_loads(kitti_root, tmp_path):
    """Plausible laser rows: a full scan (``factories.is_full_scan``) more than 50,000 points (an
    HDL-64E sweep is 64 lasers x ~2,000 azimuth steps, ~130,000 returns less the sky) in exactly
    64 rows; a camera-view crop, the rows of the lasers the camera sees (``laser_rows_error``).
    A label's projected 3D box and its 2D box describe one object: they overlap (IoU > 0.3; a box in
    the wrong frame or camera overlaps nothing), and over the folder most match closely (median IoU
    >= 0.7). KITTI's 2D boxes were drawn by people, so a close match is not promised for each box
    (measured 0.80-0.995 on the six sample frames; a tight pedestrian box is smaller than its cuboid's
    outline). Whether near cars hold LiDAR points is a property of a folder, not of each frame (a dark
    car may return no echo): test_real_data.py::check_kitti_folder."""
    n_frames = n_boxes = 0
    ious = []
    for reader in real_readers(kitti_root, tmp_path):
        for i in range(len(reader)):
            s = reader[i]
            n_frames += 1
            where = s.info.files["velodyne"]
            full = is_full_scan(s.points)
            assert torch.isfinite(s.points).all(), where
            assert s.points.shape[0] > (50_000 if full else 0), where
            assert laser_rows_error(s.points, s.layer) is None, (where, laser_rows_error(s.points, s.layer))
            assert s.info.image_size == s.image_hw and s.lidar_to_image.dtype == torch.float64, where
            assert ((s.points[:, 3] >= 0) & (s.points[:, 3] <= 1)).all(), where
            if not s.has_labels or len(s.boxes) == 0:
                continue
            b = s.boxes
            corners = box_corners(b.center, b.size, b.yaw)
            uv, depth = project(corners.reshape(-1, 3), s.lidar_to_image)
            uv, depth = uv.reshape(-1, 8, 2), depth.reshape(-1, 8)
            front = (depth > 0.1).all(1)
            h, w = s.image_hw
            rect = torch.cat([uv.amin(1), uv.amax(1)], 1).clamp(min=0)
            rect = torch.minimum(rect, torch.tensor([w, h, w, h], dtype=rect.dtype))
            iou = _iou(rect[front], b.box2d[front])
            assert (iou > 0.3).all(), (where, b.names, iou)
            ious.append(iou)
            n_boxes += int(front.sum())
    assert n_frames > 0 and n_boxes > 0
    assert torch.cat(ious).median() >= 0.7, f"median IoU of projected and labelled 2D boxes over {n_boxes} boxes"


def real_full_scan_frames(kitti_root: Path) -> list[tuple[str, str]]:
    """(subset, frame id) of every full 360-degree scan found (``is_full_scan``) that has its
    image_2 and calibration; skips the test when there is none."""
    frames = []
    for path in sorted(kitti_root.glob("*/velodyne/*.bin")):
        d, fid = path.parent.parent, path.stem
        if (d / "image_2" / f"{fid}.png").is_file() and (d / "calib" / f"{fid}.txt").is_file() and is_full_scan(load_scan(path)):
            frames.append((d.name, fid))
    if not frames:
        pytest.skip(f"no full 360-degree scan under {kitti_root} (camera-view crops only): nothing to crop")
    return frames


def test_camera_view_crops_of_real_full_scans_keep_every_layer(kitti_root, tmp_path):
    """Each full scan found, cropped to its camera's view (OpenPCDet's velodyne_reduced: the points in
    front of the camera that project into image_2) and written to a KITTI folder of its own: the
    reader sees a crop (``is_full_scan``), reads exactly the kept points, and its layer recovery
    (scan order breaks on a crop, so the elevation fallback) gives every kept point the same layer as
    the full scan's scan-order rows; the crop's rows are plausible and are those of the full scan's
    lasers that reach the image (46 of 64 on the sample frames)."""
    frames = real_full_scan_frames(kitti_root)
    crops = tmp_path / "crops"
    kept = write_camera_view_kitti(kitti_root, crops, frames)
    for subset in sorted({sub for sub, _ in frames}):
        ids = [fid for sub, fid in frames if sub == subset]
        split = write_split_file(tmp_path / f"{subset}_frames.txt", ids)
        full_reader = KittiReader(kitti_root, split, subset=subset)
        crop_reader = KittiReader(crops, split, subset=subset)
        for i, fid in enumerate(ids):
            full, crop, where = full_reader[i], crop_reader[i], f"{subset}/{fid}"
            raw = load_scan(kitti_root / subset / "velodyne" / f"{fid}.bin")
            finite = torch.isfinite(raw).all(1)  # the reader drops the others; a crop keeps none of them
            assert not kept[(subset, fid)][~finite].any() and crop.dropped["nonfinite"] == 0, where
            mask = kept[(subset, fid)][finite]  # over the full reader's points
            assert 0 < int(mask.sum()) < len(mask), where
            assert is_full_scan(full.points) and not is_full_scan(crop.points), where
            assert laser_rows_error(full.points, full.layer) is None, (where, laser_rows_error(full.points, full.layer))
            assert torch.equal(crop.points, full.points[mask]), where
            assert torch.equal(crop.layer, full.layer[mask]), (where, int((crop.layer != full.layer[mask]).sum()))
            assert laser_rows_error(crop.points, crop.layer) is None, (where, laser_rows_error(crop.points, crop.layer))
            assert len(crop.boxes) == len(full.boxes) and crop.image_hw == full.image_hw, where

"""The whole evaluation pipeline on every real frame found under $RAGNO_REAL_DATA.

Each check is a function of a folder (``check_kitti_folder``, ``check_nuscenes_folder``): the
real-data tests run it on the folder found, the constructed-frame tests on tiny KITTI folders
written here, so that what the suite accepts and rejects is shown on frames whose truth is known.

What is asserted follows from the data format and the sensors, never from our sample frames:

* per frame, always: finite points, at least one, none beyond the sensor's range, intensities
  in [0, 1], plausible laser rows; the main points of the voxels inside each stored 3D box
  project inside that box's own projection (geometry: float rounding only), which proves that
  readers, calibration, voxels and main points line up;
* over the whole folder, as most (not every) labelled object: near, unoccluded cars hold LiDAR
  points, and main points lie inside the label's hand-made 2D box. A single object may fail
  either (a dark car that returns no echo, a loose 2D box) in a valid folder; boxes put in the
  wrong place, or 2D boxes from the wrong camera, fail nearly all of them.

Any valid folder: full KITTI scans or camera-view crops (told apart per frame by
``factories.is_full_scan``), any image size, any number of frames and objects, any nuScenes scene.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import pytest
import torch
from test_kitti import write_frame, write_split

from ragno.data.fov import FovFilter
from ragno.data.io import read_image
from ragno.data.kitti import (
    CAMERAS,
    KittiObject,
    KittiReader,
    format_label_line,
    lidar_to_camera_boxes,
    objects_to_boxes,
    parse_calib,
    parse_label_file,
)
from ragno.data.layers import HDL64E_TABLE
from ragno.data.nuscenes import MIN_DEPTH, NuScenesReader, clipped_box2d
from ragno.data.voxelize import Voxelizer
from ragno.geometry import box_corners, points_in_boxes, project
from ragno.structures import Sample

from factories import camera_view_mask, is_full_scan, laser_rows_error, write_split_file

# KITTI's 2D boxes come from people, not from geometry (the devkit: 3D boxes fitted to the point
# clouds, left and right edges then drawn again on Mechanical Turk), their edges given in pixel
# coordinates of the outermost object pixels (inclusive: u2 is the last column the object covers).
# A point imaged in that last column has a continuous coordinate up to one pixel beyond it (u2 + 1
# with pixel edges at integers; u2 + 0.5 with pixel centres at integers), hence 1 px. Measured on
# the sample frames: 0 px. Hand-made, so a bound for most boxes, not for each (``kitti_label_tol_px``).
KITTI_TOL_PX = 1.0
# Float rounding. points_in_boxes includes the boundary in float32, so a point counted inside may
# sit a few float32 ulps of its box-local coordinates (|d| < 20 m: ulp 2e-6 m) outside the face it
# lies on, FLOAT_SLACK_M; a pixel (float32, |u| < 1e4) is good to PIXEL_SLACK_PX.
FLOAT_SLACK_M = 1e-5
PIXEL_SLACK_PX = 1e-3
# Both LiDARs (KITTI's HDL-64E, nuScenes' HDL-32E) report a range in a 16-bit field of 2 mm steps,
# 131.07 m at most, plus a per-laser distance correction of under 2 m: no return lies farther (the
# sample frames reach 80 m (KITTI) and 105 m (nuScenes)). The near end has no bound: nuScenes
# clouds hold returns at the LiDAR's origin.
MAX_RANGE_M = 135.0
# Near cars: a car within NEAR_CAR_M that the camera sees whole (occluded 0) is in the LiDAR's line
# of sight too, and an HDL-64E images a 1.5 m x 1.6 m car end-on at 40 m with ~6 lasers (0.33 deg
# apart: 0.23 m) x ~13 firings (0.17 deg apart or less): ~80 returns, NEAR_CAR_MIN_POINTS = 10 an
# eighth of that. Only if it reflects: dark paint, glass and grazing angles return no echo (ray
# drop), so a valid frame may hold a near car with no point (measured on the sample frames: 67 and
# 674 points on the two near cars).
NEAR_CAR_M = 40.0
NEAR_CAR_MIN_POINTS = 10


def most(good: int, bad: int) -> bool:
    """Whether ``good`` cases are most of ``good + bad`` but one: ``bad <= good + 1``.

    The rule of a folder-wide check on real objects: a valid folder may hold one object that fails
    it (so a folder with a single such object never fails on it) and at most as many more as pass;
    a systematic error (boxes in the wrong frame, the wrong camera) fails nearly all of them.
    """
    return bad <= good + 1


# --- checks shared by KITTI and nuScenes ----------------------------------------------------------


def camera_model(sample: Sample) -> tuple[torch.Tensor, torch.Tensor]:
    """The sample's camera as (K Tensor[3, 3], LiDAR/F -> camera Tensor[4, 4]), float64, with
    ``K @ to_camera[:3] == lidar_to_image``. KITTI: ``P = K [I | K^-1 P[:, 3]]`` (P2 or P3 holds the
    camera's offset from the rectified frame in its last column); nuScenes: the stored calibration."""
    calib = sample.info.calib
    if sample.info.dataset == "nuscenes":
        return calib.intrinsic.double(), calib.f_to_camera.double()
    P = getattr(calib, CAMERAS[sample.info.camera]).double()
    K = P[:, :3]
    offset = torch.eye(4, dtype=torch.float64)
    offset[:3, 3] = torch.linalg.solve(K, P[:, 3])
    return K, offset @ calib.velo_to_rect


def own_box2d(sample: Sample) -> torch.Tensor:
    """Each stored box's own image rectangle, Tensor[N, 4] float64: its 8 corners (from the stored
    float32 centre, size and yaw) clipped at the near plane (``clipped_box2d``), NaN where unseen."""
    b = sample.boxes
    K, to_camera = camera_model(sample)
    corners = box_corners(b.center.double(), b.size.double(), b.yaw.double())
    corners_cam = corners @ to_camera[:3, :3].T + to_camera[:3, 3]
    return clipped_box2d(corners_cam, K, sample.image_hw)[0]


def box_main_pixels(sample) -> tuple[list[int], list[torch.Tensor], list[torch.Tensor]]:
    """For each box of ``sample`` (in view, voxels through the evaluation pipeline) whose ground-truth
    box holds voxel main points: the box index, those main points' pixels and camera depths."""
    s = FovFilter()(sample, torch.Generator())
    vox = Voxelizer()(s)
    boxes = sample.boxes
    if len(boxes) == 0 or len(vox) == 0:
        return [], [], []
    inside = points_in_boxes(vox.main_point, boxes.center, boxes.size, boxes.yaw)  # [N, V]
    _, depth = project(vox.main_point, sample.lidar_to_image)
    found = [i for i in range(len(boxes)) if inside[i].any()]  # a handful of boxes per frame in a test
    return found, [vox.main_pixel[inside[i]].double() for i in found], [depth[inside[i]].double() for i in found]


def excess_px(uv: torch.Tensor, box: torch.Tensor) -> torch.Tensor:
    """How far (px) each pixel Tensor[M, 2] lies outside the rectangle (u1, v1, u2, v2), Tensor[M]."""
    b = box.double()
    return torch.stack([b[0] - uv[:, 0], uv[:, 0] - b[2], b[1] - uv[:, 1], uv[:, 1] - b[3]], 1).clamp(min=0).amax(1)


def moved_px(sample, depth: torch.Tensor, delta: float | torch.Tensor, near: float = 0.0) -> torch.Tensor:
    """Bound (px) on how far the pixel of a point at camera ``depth`` (Tensor[M]) moves when the
    point moves by up to ``delta`` (m): u = f x / z + c gives |du| <= (f + |u - c|) |dp| / z, and
    |u - c| <= max(W, H) for a pixel in the image (to first order in delta / z); infinite where
    ``depth - delta`` is not beyond ``near``."""
    f = float(camera_model(sample)[0][:2, :2].abs().max())
    z = depth - delta
    bound = (f + max(sample.image_hw)) * delta / z.clamp(min=1e-9)
    return torch.where(z > near, bound, torch.full_like(bound, math.inf))


def lidar_origin(sample: Sample) -> torch.Tensor:
    """Where the LiDAR sits in the points' frame, Tensor[3] float64 (KITTI: the origin)."""
    if sample.info.dataset == "nuscenes":
        return sample.info.calib.lidar_to_f[:3, 3].double()
    return torch.zeros(3, dtype=torch.float64)


def check_frame(sample: Sample, where: str) -> None:
    """What every frame of a valid folder satisfies, as read: finite points, at least one (a
    spinning LiDAR always hits the ground the camera sees), none beyond ``MAX_RANGE_M`` of the
    LiDAR, intensities in [0, 1] (KITTI's reflectance; nuScenes' 0-255 scaled), plausible laser
    rows (KITTI: ``laser_rows_error``; nuScenes: the ring field's 0-31)."""
    p = sample.points
    assert p.shape[0] > 0, f"{where}: no point"
    assert torch.isfinite(p).all(), f"{where}: non-finite points"
    far = float((p[:, :3].double() - lidar_origin(sample)).norm(dim=1).max())
    assert far <= MAX_RANGE_M, f"{where}: a point {far:.1f} m from the LiDAR, beyond its {MAX_RANGE_M} m"
    assert ((p[:, 3] >= 0) & (p[:, 3] <= 1)).all(), f"{where}: intensity outside [0, 1]"
    if sample.info.dataset == "kitti":
        assert laser_rows_error(p, sample.layer) is None, (where, laser_rows_error(p, sample.layer))
    else:
        assert int(sample.layer.min()) >= 0 and int(sample.layer.max()) <= 31, where


def check_main_points_in_own_boxes(sample: Sample, where: str) -> list[tuple[int, torch.Tensor, torch.Tensor]]:
    """(box index, main pixels, depths) of each box holding main points, after asserting that they
    project inside the box's own projection (``own_box2d``) but for float rounding: inside a convex
    box, a point projects inside the hull of its projected corners, clipped at the near plane where
    the box crosses it. Geometry alone: holds for every box of every valid frame."""
    found = list(zip(*box_main_pixels(sample)))
    if not found:
        return []
    own = own_box2d(sample)
    for i, uv, depth in found:
        name = f"{where} box {i} ({sample.boxes.names[i]})"
        assert torch.isfinite(own[i]).all(), f"{name}: holds main points but its projection misses the image"
        e, tol = excess_px(uv, own[i]), PIXEL_SLACK_PX + moved_px(sample, depth, FLOAT_SLACK_M)
        assert (e <= tol).all(), f"{name}: main point {float(e.max()):.4f} px outside its box's projection"
    return found


# --- KITTI ---------------------------------------------------------------------------------------


def kitti_label_rounding_m(size: torch.Tensor) -> torch.Tensor:
    """How far (m) a point of a label's box, as written with KITTI's 2 decimals, may lie from the
    box it was rounded from (the one the 2D box was drawn against), Tensor[N] for ``size`` Tensor[N, 3]
    (l, w, h): the centre within |(0.005, 0.0075, 0.005)| (bottom-face location, half the height),
    a corner within a further |(0.0025,) * 3| (the dimensions), and 0.005 rad of heading turn a point
    by up to 0.005 x its horizontal offset, at most half the footprint's diagonal."""
    s = size.double()
    return 0.0104 + 0.0044 + 0.005 * torch.hypot(s[:, 0], s[:, 1]) / 2


def kitti_label_tol_px(sample: Sample, i: int, depth: torch.Tensor) -> torch.Tensor:
    """Per main point of box ``i`` (camera ``depth`` Tensor[M]), how far (px) it may lie outside the
    label's 2D box when the 2D box is that of the label's 3D box: ``KITTI_TOL_PX`` (the inclusive
    pixel edge), the label's rounding (``kitti_label_rounding_m``) and float rounding. KITTI's 2D
    boxes are hand-made (the devkit: left and right edges redrawn on Mechanical Turk where a
    pedestrian's fixed-size box fits badly), so most boxes keep to it, not each."""
    delta = FLOAT_SLACK_M + float(kitti_label_rounding_m(sample.boxes.size[i : i + 1])[0])
    return KITTI_TOL_PX + PIXEL_SLACK_PX + moved_px(sample, depth, delta)


def near_unoccluded_cars(sample: Sample) -> torch.Tensor:
    """Bool Tensor[N]: the Car boxes (Car, Van) within ``NEAR_CAR_M`` (horizontal, from the LiDAR)
    that the camera sees unoccluded; on a camera-view crop only those at least half inside the
    image (truncation < 0.5), as a crop keeps only the points that project into the image."""
    b = sample.boxes
    near = (b.label == 0) & (b.occluded == 0) & (b.center[:, :2].norm(dim=1) < NEAR_CAR_M)
    if not is_full_scan(sample.points):
        near &= b.truncated < 0.5
    return near


@dataclass
class KittiFolderReport:
    """What ``check_kitti_folder`` saw, for the tests' messages and output.

    Attributes:
        frames: frames read (every subset).
        near_cars: (frame/box, LiDAR points inside the box) of each near unoccluded car.
        label_boxes: (frame/box, worst excess over its tolerance (px, <= 0 within)) of each
            unoccluded labelled box holding main points.
        own_boxes: boxes whose main points were checked against their own projection.
    """

    frames: int = 0
    near_cars: list[tuple[str, int]] = field(default_factory=list)
    label_boxes: list[tuple[str, float]] = field(default_factory=list)
    own_boxes: int = 0

    def near_cars_held(self) -> tuple[list[tuple[str, int]], list[tuple[str, int]]]:
        """(near cars holding >= ``NEAR_CAR_MIN_POINTS`` points, those holding fewer)."""
        held = [c for c in self.near_cars if c[1] >= NEAR_CAR_MIN_POINTS]
        return held, [c for c in self.near_cars if c[1] < NEAR_CAR_MIN_POINTS]

    def summary(self) -> str:
        held, empty = self.near_cars_held()
        outside = [b for b in self.label_boxes if b[1] > 0]
        points = sorted(n for _, n in self.near_cars)
        spread = f" (min {points[0]}, median {points[len(points) // 2]}, max {points[-1]})" if points else ""
        return (
            f"{self.frames} frames; near unoccluded cars: {len(held)} hold >= {NEAR_CAR_MIN_POINTS} LiDAR points, "
            f"{len(empty)} fewer {_some(empty)}{spread}; {self.own_boxes} boxes hold main points; of the "
            f"{len(self.label_boxes)} unoccluded ones, {len(outside)} beyond their 2D box's tolerance {_some(outside)}"
        )


def _some(items: list, n: int = 10) -> str:
    """The first ``n`` of ``items`` for a message, and how many more."""
    return str(items[:n])[:-1] + (f", ... {len(items) - n} more]" if len(items) > n else "]")


def kitti_frames(root: Path, tmp: Path) -> Iterator[tuple[str, Sample]]:
    """("subset/frame id", sample) of every frame found under ``root`` (each .bin of training/ and
    testing/, through split files of our own, not ImageSets); fails when there is none."""
    found = 0
    for subset in ("training", "testing"):
        ids = sorted(p.stem for p in (root / subset / "velodyne").glob("*.bin"))
        if not ids:
            continue
        reader = KittiReader(root, split=write_split_file(tmp / f"all_{subset}.txt", ids), subset=subset)
        for i in range(len(reader)):
            found += 1
            yield f"{subset}/{reader.frame_ids[i]}", reader[i]
    assert found, f"no KITTI frame under {root} (no training/ or testing/ velodyne/*.bin)"


def check_kitti_folder(root: Path, tmp: Path) -> KittiFolderReport:
    """Every check of a KITTI folder (module docstring); returns what it saw.

    Per frame: ``check_frame`` and ``check_main_points_in_own_boxes``. Over the folder (``most``):
    near unoccluded cars (``near_unoccluded_cars``) hold at least ``NEAR_CAR_MIN_POINTS`` LiDAR
    points, and the main points of unoccluded boxes keep within ``kitti_label_tol_px`` of the
    label's 2D box. Neither holds for every object of every valid folder: a car whose paint, glass
    or angle returns no echo holds no point (ray drop), and hand-made 2D boxes may be loose. But a
    folder whose boxes land off their objects leaves nearly every near car empty, and 2D boxes from
    another camera or frame leave nearly every box's main points outside.
    """
    report = KittiFolderReport()
    for where, s in kitti_frames(root, tmp):
        report.frames += 1
        check_frame(s, where)
        b = s.boxes
        if len(b) == 0:
            continue
        near = near_unoccluded_cars(s)
        inside = points_in_boxes(s.points, b.center[near], b.size[near], b.yaw[near]).sum(1)
        report.near_cars += [(f"{where} box {i}", int(n)) for i, n in zip(near.nonzero().flatten().tolist(), inside)]
        found = check_main_points_in_own_boxes(s, where)
        report.own_boxes += len(found)
        for i, uv, depth in found:
            if int(b.occluded[i]) != 0 or not torch.isfinite(b.box2d[i]).all():
                continue
            over = excess_px(uv, b.box2d[i]) - kitti_label_tol_px(s, i, depth)
            report.label_boxes.append((f"{where} box {i} ({b.names[i]})", round(float(over.max()), 3)))
    print(report.summary())
    held, empty = report.near_cars_held()
    assert most(len(held), len(empty)), (
        f"{len(empty)} of {len(report.near_cars)} near unoccluded cars hold fewer than {NEAR_CAR_MIN_POINTS} "
        f"LiDAR points, more than the {len(held)} that hold them plus one: boxes off their objects? {report.summary()}"
    )
    outside = sum(over > 0 for _, over in report.label_boxes)
    assert most(len(report.label_boxes) - outside, outside), (
        f"{outside} of {len(report.label_boxes)} unoccluded boxes have main points outside their 2D box "
        f"(beyond kitti_label_tol_px), more than those inside plus one: 2D boxes of another camera? {report.summary()}"
    )
    return report


def test_real_kitti_folder(kitti_root, tmp_path):
    """``check_kitti_folder`` on the KITTI folder found: every frame of it, every check."""
    report = check_kitti_folder(kitti_root, tmp_path)
    assert report.frames > 0


# --- constructed KITTI frames: a car with no LiDAR point in its box, and broken folders ---------

#: The ground under the LiDAR (KITTI's HDL-64E sits 1.73 m above it) and a wall ahead, in the LiDAR
#: frame; the constructed frame's calibration is ``test_kitti.calib_text``'s (camera 1.65 m up).
GROUND_Z = -1.73
WALL_X = 45.0
#: (centre x, y in the LiDAR frame, yaw, returns an echo): the issue's car, unoccluded and
#: untruncated 20 m away on the left, whose paint returns nothing, and two cars that reflect.
CARS = ((17.0, 10.0, 0.0, False), (12.0, -2.0, 0.3, True), (30.0, 4.0, -0.2, True))
CAR_SIZE = (4.0, 1.6, 1.5)  # l, w, h (m); each box's bottom 2 cm above the ground
AZIMUTH_STEP_DEG = 0.2


def _ray_box_t(origin: torch.Tensor, dirs: torch.Tensor, center, size, yaw) -> torch.Tensor:
    """Distance along each ray (origin Tensor[R, 3], unit dirs Tensor[R, 3]) to where it enters
    the box (float64, slab method in the box's frame), inf where it misses."""
    c, s = math.cos(float(yaw)), math.sin(float(yaw))
    rot = torch.tensor([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)  # world -> box
    o = (origin - center.double()) @ rot.T
    d = dirs @ rot.T
    d = torch.where(d.abs() < 1e-12, torch.full_like(d, 1e-12), d)
    half = size.double() / 2
    t1, t2 = (-half - o) / d, (half - o) / d
    t_in, t_out = torch.minimum(t1, t2).amax(1), torch.maximum(t1, t2).amin(1)
    return torch.where((t_out >= t_in) & (t_in > 0), t_in, torch.full_like(t_in, math.inf))


def _scan(boxes, echo: list[bool]) -> torch.Tensor:
    """A full-circle HDL-64E scan, Tensor[P, 4] float32 in KITTI's order (laser row after row, top
    first, each counter-clockwise from azimuth 0), of the ground, the wall and ``boxes``: each ray
    returns at its first hit, none where that is a box without ``echo`` or where it hits nothing.
    Each laser's origin and elevation come from ``HDL64E_TABLE``, so the reader's rows are exact."""
    table = torch.tensor(HDL64E_TABLE, dtype=torch.float64)
    az = torch.deg2rad(torch.arange(0.0, 360.0, AZIMUTH_STEP_DEG, dtype=torch.float64))
    el = torch.deg2rad(table[:, 0])[:, None].expand(-1, len(az)).reshape(-1)
    a = az[None, :].expand(len(table), -1).reshape(-1)
    origin = torch.zeros(len(a), 3, dtype=torch.float64)
    origin[:, 2] = table[:, 1][:, None].expand(-1, len(az)).reshape(-1)
    dirs = torch.stack([el.cos() * a.cos(), el.cos() * a.sin(), el.sin()], 1)
    inf = torch.full_like(a, math.inf)
    hits = [
        torch.where(dirs[:, 2] < 0, (GROUND_Z - origin[:, 2]) / dirs[:, 2], inf),
        torch.where(dirs[:, 0] > 0, (WALL_X - origin[:, 0]) / dirs[:, 0], inf),
        *(_ray_box_t(origin, dirs, boxes.center[k], boxes.size[k], boxes.yaw[k]) for k in range(len(boxes))),
    ]
    t, first = torch.stack(hits, 1).min(1)
    returns = torch.isfinite(t) & torch.tensor([True, True, *echo])[first]
    xyz = origin + t[:, None] * dirs
    return torch.cat([xyz, torch.full_like(t[:, None], 0.3)], 1)[returns].float()


def write_ray_drop_kitti(root: Path, shift_3d_m: float = 0.0, shift_2d_px: float = 0.0) -> None:
    """A one-frame KITTI folder of a camera-view crop (the issue's kind) at ``root``: velodyne,
    image_2, calib and label_2 (``test_kitti.write_frame``) and ImageSets, with the ``CARS``: the
    dark one holds no point in its box and has ground points round it, the others hold points.

    Labels as KITTI's: 3D boxes with 2 decimals, each 2D box that of its 3D box's projection. The
    scan is cast against the boxes the reader makes of those labels, so it sees exactly them.

    Args:
        shift_3d_m: labels whose 3D boxes are moved by this (m) to the left of where the objects
            are (as a reader that puts boxes in the wrong frame would see them), 2D boxes kept.
        shift_2d_px: labels whose 2D boxes are moved by this (px) to the right (as another camera
            would see the objects), 3D boxes kept.
    """
    write_frame(root, "000000", labels="")  # the calibration and image_2 first
    d = root / "training"
    calib = parse_calib(d / "calib" / "000000.txt")
    h = CAR_SIZE[2]
    center = torch.tensor([(x, y, GROUND_Z + 0.02 + h / 2) for x, y, _, _ in CARS], dtype=torch.float64)
    size = torch.tensor([CAR_SIZE] * len(CARS), dtype=torch.float64)
    yaw = torch.tensor([c[2] for c in CARS], dtype=torch.float64)

    def objects(center: torch.Tensor, box2d: list[tuple[float, ...]]) -> list[KittiObject]:
        loc, dims, rot_y, alpha = lidar_to_camera_boxes(center, size, yaw, calib)
        return [
            KittiObject("Car", 0.0, 0, float(alpha[k]), box2d[k], *dims[k].tolist(), tuple(loc[k].tolist()), float(rot_y[k]))
            for k in range(len(CARS))
        ]

    def read_back(objs: list[KittiObject]):  # the boxes the reader makes of these label lines
        (d / "label_2" / "000000.txt").write_text("".join(format_label_line(o) + "\n" for o in objs))
        return objects_to_boxes(parse_label_file(d / "label_2" / "000000.txt"), calib)[0]

    boxes = read_back(objects(center, [(0.0, 0.0, 1.0, 1.0)] * len(CARS)))
    hw = tuple(read_image(d / "image_2" / "000000.png").shape[:2])
    corners = box_corners(boxes.center.double(), boxes.size.double(), boxes.yaw.double())
    uv, depth = project(corners.reshape(-1, 3), calib.lidar_to_image("image_2"))
    uv = uv.double().reshape(-1, 8, 2)
    assert (depth > 0).all() and (uv >= 0).all() and (uv[..., 0] <= hw[1] - 1).all() and (uv[..., 1] <= hw[0] - 1).all()
    box2d = [(float(u[:, 0].min()) + shift_2d_px, float(u[:, 1].min()), float(u[:, 0].max()) + shift_2d_px,
              float(u[:, 1].max())) for u in uv]  # fmt: skip
    points = _scan(boxes, [c[3] for c in CARS])
    points = points[camera_view_mask(points, calib.lidar_to_image("image_2"), hw)]
    moved = center + torch.tensor([0.0, shift_3d_m, 0.0], dtype=torch.float64)
    write_frame(root, "000000", points=points, labels="".join(format_label_line(o) + "\n" for o in objects(moved, box2d)))
    write_split(root, "train", ["000000"])
    write_split(root, "trainval", ["000000"])


def test_a_car_with_no_lidar_point_in_its_box_passes_the_kitti_checks(tmp_path):
    """The issue's frame: a camera-view crop whose unoccluded, untruncated car 20 m away on the left
    holds no LiDAR point inside its box, only ground points round it (ray drop), beside two cars
    that reflect. A valid frame: ``check_kitti_folder`` accepts it, as it does a real folder."""
    root = tmp_path / "kitti"
    write_ray_drop_kitti(root)
    s = KittiReader(root, split="trainval")[0]
    assert not is_full_scan(s.points)
    dark = s.boxes.center[0]
    inside = points_in_boxes(s.points, s.boxes.center, s.boxes.size, s.boxes.yaw).sum(1)
    around = (s.points[:, :3] - dark).norm(dim=1) < 3.0
    assert inside[0] == 0 and inside[1:].min() >= NEAR_CAR_MIN_POINTS, inside
    assert around.sum() > 0 and (s.points[around, 2] < GROUND_Z + 0.01).all()  # ground points only
    assert near_unoccluded_cars(s).all() and float(dark[:2].norm()) == pytest.approx(19.7, abs=0.1)

    report = check_kitti_folder(root, tmp_path / "splits")
    held, empty = report.near_cars_held()
    assert len(held) == 2 and [n for _, n in empty] == [0]
    assert report.own_boxes == 2 and len(report.label_boxes) == 2 and all(over <= 0 for _, over in report.label_boxes)


@pytest.mark.parametrize(
    ("shift", "message"),
    [
        ({"shift_3d_m": 4.0}, "near unoccluded cars hold fewer than"),  # boxes off their objects
        ({"shift_2d_px": 40.0}, "unoccluded boxes have main points outside their 2D box"),  # another camera
    ],
)
def test_kitti_checks_reject_misplaced_boxes(tmp_path, shift, message):
    """The same frame with its boxes where a broken reader would put them fails ``check_kitti_folder``:
    3D boxes 4 m off their objects leave all three near cars empty; 2D boxes 40 px off (image_3
    sees a car 12 m away 32 px off where image_2 does) leave main points of both cars that hold
    them outside."""
    root = tmp_path / "kitti"
    write_ray_drop_kitti(root, **shift)
    with pytest.raises(AssertionError, match=message):
        check_kitti_folder(root, tmp_path / "splits")


# --- nuScenes ------------------------------------------------------------------------------------


def nuscenes_tilt_m(sample, i: int) -> float:
    """How far (m) a point of box ``i`` as stored (upright in the frame F: a heading only) may lie
    from the exact box, which is upright in the nuScenes global frame (annotations have a heading
    only) and so tilted in F by the ego vehicle's pitch and roll at the LiDAR's timestamp.

    F's z axis (the ego's) is tilted by tau = acos(f_to_global[2, 2]) from the global one. The stored
    box is the exact one turned by theta <= tau + tau^2 / 4 <= 2 tau (the tilt, plus the heading
    error of ``yaw_of``: a tilt by tau turns a horizontal direction's heading by at most
    (1 - cos tau) / 2), so a point at offset u from the centre (|u| <= |size| / 2) lies within
    2 sin(theta / 2) |u| <= 2 tau |size| / 2 of its counterpart in the exact box: the bound
    test_nuscenes.py::test_real_boxes checks on every box's corners."""
    tau = math.acos(min(1.0, float(sample.info.calib.f_to_global[2, 2])))
    return 2 * tau * float(sample.boxes.size[i].double().norm()) / 2


#: Objects this near the LiDAR (horizontally) lie inside the BEV grid of the camera that sees them
#: (0-50 m ahead, +-25 m aside: x = d cos(phi) >= 0 and |y| <= d for the cameras within 90 deg).
NUSCENES_NEAR_M = 25.0


def nuscenes_objects_with_points(folder: Path) -> int:
    """Annotations of a nuScenes version folder that the annotation itself says hold LiDAR points
    (``num_lidar_pts`` > 0, counted by nuScenes on the keyframe's own sweep) within
    ``NUSCENES_NEAR_M`` of the ego at the keyframe's LiDAR time: from the tables alone, whatever a
    reader does with them."""
    tables = {n: json.loads((folder / f"{n}.json").read_text()) for n in ("sample_annotation", "sample_data", "ego_pose")}
    pose = {p["token"]: p["translation"] for p in tables["ego_pose"]}
    ego = {
        d["sample_token"]: pose[d["ego_pose_token"]]
        for d in tables["sample_data"]
        if d.get("is_key_frame") and str(d.get("filename", "")).startswith("samples/LIDAR_TOP/") and d["ego_pose_token"] in pose
    }
    return sum(
        1 for a in tables["sample_annotation"]
        if int(a.get("num_lidar_pts", 0)) > 0 and a["sample_token"] in ego
        and math.dist(a["translation"][:2], ego[a["sample_token"]][:2]) < NUSCENES_NEAR_M
    )  # fmt: skip


def check_nuscenes_folder(root: Path) -> tuple[int, int, int]:
    """Every check of a nuScenes folder, on every sample of every version folder and scene found
    (night scenes too: ``day_only=False``); returns (samples, boxes checked, annotations with points).

    Per sample: ``check_frame``; main points inside a stored box project inside that box's own
    projection (``check_main_points_in_own_boxes``: rounding only), and inside the reader's projected
    box (that of the exact, tilted box) but for the tilt's bound (``nuscenes_tilt_m``: a truck's main
    point was 0.8 px outside it in CAM_BACK_RIGHT of another scene; the sample scene's projected
    boxes differ from the stored boxes' projections by up to 16 px). Over the folder: some box holds
    main points where the annotations say objects near the ego hold LiDAR points
    (``nuscenes_objects_with_points``); a folder without (v1.0-test has no annotations) has none to check.
    """
    versions = [p for p in sorted(root.iterdir()) if p.is_dir() and (p / "sample.json").is_file()]
    assert versions, f"no nuScenes version folder (holding sample.json) under {root}"
    samples = checked = with_points = 0
    for version in versions:
        reader = NuScenesReader(root, version=version.name, day_only=False)
        with_points += nuscenes_objects_with_points(version)
        for k in range(len(reader)):
            s = reader[k]
            samples += 1
            check_frame(s, s.info.frame_id)
            for i, uv, depth in check_main_points_in_own_boxes(s, s.info.frame_id):
                where = f"{s.info.frame_id} box {i} ({s.boxes.names[i]})"
                assert torch.isfinite(s.boxes.box2d[i]).all(), where
                # The reader's box2d is the exact box's projection: the point's counterpart in the
                # exact box lies in front of the near plane (depth - delta > MIN_DEPTH, else no bound).
                delta = FLOAT_SLACK_M + nuscenes_tilt_m(s, i)
                e, tol = excess_px(uv, s.boxes.box2d[i]), PIXEL_SLACK_PX + moved_px(s, depth, delta, MIN_DEPTH)
                assert (e <= tol).all(), f"{where}: main point {float((e - tol).max()):.2f} px beyond the tilt's bound"
                checked += 1
    print(f"{samples} samples, {checked} boxes hold main points; {with_points} annotations near the ego hold LiDAR points")
    assert checked > 0 or with_points == 0, (
        f"no box holds main points, yet {with_points} annotations near the ego hold LiDAR points: boxes off their objects?"
    )
    return samples, checked, with_points


def test_nuscenes_main_points_project_inside_projected_boxes(nuscenes_root):
    """``check_nuscenes_folder`` on the nuScenes folder found: every sample of it, every check."""
    samples, _, _ = check_nuscenes_folder(nuscenes_root)
    assert samples > 0

"""The whole evaluation pipeline on every real frame found under $RAGNO_REAL_DATA.

For each labelled object, the main points of the voxels inside its ground-truth box project inside
its 2D box (KITTI: the label's box; nuScenes: the projected box), which proves that readers,
calibration, voxels and main points line up. Any valid folder: full KITTI scans or camera-view
crops (told apart per frame by ``factories.is_full_scan``), any image size, any number of frames.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch

from ragno.data.fov import FovFilter
from ragno.data.grid import BEVGrid
from ragno.data.kitti import KittiReader
from ragno.data.nuscenes import MIN_DEPTH, NuScenesReader, clipped_box2d
from ragno.data.voxelize import Voxelizer
from ragno.geometry import box_corners, points_in_boxes, project

from factories import all_kitti_frames_split, laser_rows_error

GRID = BEVGrid()
# KITTI's 2D boxes are drawn by hand around the object's pixels, their edges given in pixel
# coordinates of the outermost object pixels (inclusive: u2 is the last column the object covers).
# A point imaged in that last column has a continuous coordinate up to one pixel beyond it (u2 + 1
# with pixel edges at integers; u2 + 0.5 with pixel centres at integers), hence 1 px. Measured on
# the sample frames: 0 px.
KITTI_TOL_PX = 1.0
# nuScenes: float rounding. points_in_boxes includes the boundary in float32, so a point counted
# inside may sit a few float32 ulps of its box-local coordinates (|d| < 20 m: ulp 2e-6 m) outside
# the face it lies on, FLOAT_SLACK_M; a pixel (float32, |u| < 1e4) is good to PIXEL_SLACK_PX.
FLOAT_SLACK_M = 1e-5
PIXEL_SLACK_PX = 1e-3


def all_kitti_frames(root: Path, tmp: Path) -> KittiReader:
    """A reader over every frame of training/ (all .bin files found), through a split file of our own."""
    return KittiReader(root, split=all_kitti_frames_split(root, tmp), subset="training")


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


def check_main_points_in_boxes(sample, tol: float) -> list[float]:
    """Worst excess (px) of each box's main points outside its 2D box (``Boxes.box2d``), at most ``tol``."""
    worst = []
    for i, uv, _ in zip(*box_main_pixels(sample)):
        b = sample.boxes.box2d[i]
        if not torch.isfinite(b).all():
            continue
        worst.append(float(excess_px(uv, b).max()))
        name = sample.boxes.names[i]
        assert worst[-1] <= tol, f"{sample.info.frame_id} box {i} ({name}): main point {worst[-1]:.2f} px outside its 2D box"
    return worst


def test_kitti_main_points_project_inside_2d_boxes(kitti_root, tmp_path):
    reader = all_kitti_frames(kitti_root, tmp_path)
    checked = 0
    for i in range(len(reader)):
        s = reader[i]
        assert laser_rows_error(s.points, s.layer) is None, (s.info.frame_id, laser_rows_error(s.points, s.layer))
        checked += len(check_main_points_in_boxes(s, KITTI_TOL_PX))
    assert checked > 0  # 8 boxes on the six sample frames hold main points, 3 on crops of two of them


def moved_px(sample, depth: torch.Tensor, delta: float, near: float = 0.0) -> torch.Tensor:
    """Bound (px) on how far the pixel of a point at camera ``depth`` (Tensor[M]) moves when the
    point moves by up to ``delta`` (m): u = f x / z + c gives |du| <= (f + |u - c|) |dp| / z, and
    |u - c| <= max(W, H) for a pixel in the image (to first order in delta / z); infinite where
    ``depth - delta`` is not beyond ``near``."""
    f = float(sample.info.calib.intrinsic[:2, :2].abs().max())
    z = depth - delta
    bound = (f + max(sample.image_hw)) * delta / z.clamp(min=1e-9)
    return torch.where(z > near, bound, torch.full_like(bound, math.inf))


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


def test_nuscenes_main_points_project_inside_projected_boxes(nuscenes_root):
    """Main points inside a stored box project inside that box's own projection (its 8 corners,
    clipped at the near plane: ``clipped_box2d``) but for float rounding, and inside the reader's
    projected box (that of the exact, tilted box) but for the tilt's bound (``nuscenes_tilt_m``: a
    truck's main point was 0.8 px outside it in CAM_BACK_RIGHT of another scene; the sample scene's
    projected boxes differ from the stored boxes' projections by up to 16 px)."""
    versions = [p.name for p in nuscenes_root.iterdir() if p.is_dir() and (p / "sample.json").is_file()]
    assert versions
    checked = 0
    for version in versions:
        reader = NuScenesReader(nuscenes_root, version=version)
        for k in range(len(reader)):
            s = reader[k]
            assert int(s.layer.min()) >= 0 and int(s.layer.max()) <= 31
            calib, b = s.info.calib, s.boxes
            corners = box_corners(b.center.double(), b.size.double(), b.yaw.double())
            corners_cam = corners @ calib.f_to_camera[:3, :3].T + calib.f_to_camera[:3, 3]
            own, _ = clipped_box2d(corners_cam, calib.intrinsic, s.image_hw)
            for i, uv, depth in zip(*box_main_pixels(s)):
                where = f"{s.info.frame_id} box {i} ({b.names[i]})"
                assert torch.isfinite(own[i]).all() and torch.isfinite(b.box2d[i]).all(), where
                # Inside its own (convex) box, a point projects inside the hull of the box's projected
                # corners, clipped at the near plane where the box crosses it: rounding only.
                e, tol = excess_px(uv, own[i]), PIXEL_SLACK_PX + moved_px(s, depth, FLOAT_SLACK_M)
                assert (e <= tol).all(), f"{where}: main point {float(e.max()):.4f} px outside its box's projection"
                # The reader's box2d is the exact box's projection: the point's counterpart in the
                # exact box lies in front of the near plane (depth - delta > MIN_DEPTH, else no bound).
                delta = FLOAT_SLACK_M + nuscenes_tilt_m(s, i)
                e, tol = excess_px(uv, b.box2d[i]), PIXEL_SLACK_PX + moved_px(s, depth, delta, MIN_DEPTH)
                assert (e <= tol).all(), f"{where}: main point {float((e - tol).max()):.2f} px beyond the tilt's bound"
                checked += 1
    assert checked > 0

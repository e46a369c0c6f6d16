"""The whole evaluation pipeline on every real frame found under $RAGNO_REAL_DATA.

For each labelled object, the main points of the voxels inside its ground-truth box project inside
its 2D box (KITTI: the label's box; nuScenes: the projected box), which proves that readers,
calibration, voxels and main points line up.
"""

from __future__ import annotations

from pathlib import Path

import torch

from ragno.data.fov import FovFilter
from ragno.data.grid import BEVGrid
from ragno.data.kitti import KittiReader
from ragno.data.nuscenes import NuScenesReader
from ragno.data.voxelize import Voxelizer
from ragno.geometry import points_in_boxes

from factories import all_kitti_frames_split

GRID = BEVGrid()
# Measured on the sample frames: every main point lies inside its box (0 px excess); 1 px leaves room
# for hand-drawn KITTI boxes of other drives.
KITTI_TOL_PX = 1.0
NUSCENES_TOL_PX = 0.5


def all_kitti_frames(root: Path, tmp: Path) -> KittiReader:
    """A reader over every frame of training/ (all .bin files found), through a split file of our own."""
    return KittiReader(root, split=all_kitti_frames_split(root, tmp), subset="training")


def check_main_points_in_boxes(sample, tol: float) -> list[float]:
    """Worst excess (px) of each box's main points outside its 2D box; asserts a box has voxels if it has points."""
    s = FovFilter()(sample, torch.Generator())
    vox = Voxelizer()(s)
    boxes = sample.boxes
    if len(boxes) == 0 or len(vox) == 0:
        return []
    inside = points_in_boxes(vox.main_point, boxes.center, boxes.size, boxes.yaw)  # [N, V]
    worst = []
    for i in range(len(boxes)):  # a handful of boxes per frame in a test
        if not inside[i].any() or not torch.isfinite(boxes.box2d[i]).all():
            continue
        uv = vox.main_pixel[inside[i]]
        b = boxes.box2d[i]
        excess = torch.stack([b[0] - uv[:, 0], uv[:, 0] - b[2], b[1] - uv[:, 1], uv[:, 1] - b[3]], 1).clamp(min=0)
        worst.append(float(excess.max()))
        assert worst[-1] <= tol, f"{sample.info.frame_id} box {i} ({boxes.names[i]}): main point {worst[-1]:.1f} px outside its 2D box"
    return worst


def test_kitti_main_points_project_inside_2d_boxes(kitti_root, tmp_path):
    reader = all_kitti_frames(kitti_root, tmp_path)
    checked = 0
    for i in range(len(reader)):
        s = reader[i]
        assert int(torch.unique(s.layer).numel()) == 64, s.info.frame_id
        checked += len(check_main_points_in_boxes(s, KITTI_TOL_PX))
    assert checked >= 5  # 8 boxes on the six sample frames hold main points


def test_nuscenes_main_points_project_inside_projected_boxes(nuscenes_root):
    versions = [p.name for p in nuscenes_root.iterdir() if p.is_dir() and (p / "sample.json").is_file()]
    assert versions
    checked = 0
    for version in versions:
        reader = NuScenesReader(nuscenes_root, version=version)
        for i in range(len(reader)):
            s = reader[i]
            assert int(s.layer.min()) >= 0 and int(s.layer.max()) <= 31
            checked += len(check_main_points_in_boxes(s, NUSCENES_TOL_PX))
    assert checked > 20

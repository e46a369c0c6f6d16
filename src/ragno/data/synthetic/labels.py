"""Per-camera labels of the labelled objects, computed from the scene and the rendered view.

* truncation: fraction of the projected 3D box (its bounding rectangle, clipped at the near plane)
  that falls outside the image, as KITTI defines it ("leaving image boundaries").
* visible fraction: pixels where the object is the first surface (instance map) over the pixels it
  would cover alone (its unoccluded silhouette from the same render): 1 exactly when nothing hides
  it, independent of truncation. KITTI occlusion level: >= 0.9 -> 0 (fully visible), >= 0.5 -> 1
  (partly), > 0 -> 2 (largely occluded), 0 -> 3 (unknown: not seen at all).
* 2D box: the extent of the visible pixels (u1, v1, u2, v2), pixel (i, j) covering [i, i+1) x [j, j+1);
  the image-clipped projected box when no pixel is visible.
* An object gets a label in a view when its silhouette has a pixel in the image (KITTI labels what
  the camera sees); ``visible_in_image`` says whether any of it is unoccluded. Objects keep their
  label with 0 LiDAR points (``num_lidar_points`` says so).
"""

from __future__ import annotations

import math

import numpy as np

from ragno.data.synthetic.camera import projected_bounds
from ragno.data.synthetic.records import CameraView, ObjectLabel
from ragno.data.synthetic.scene import Scene, footprint

#: Visible fractions at or above which the KITTI occlusion level is 0, then 1.
OCCLUSION_THRESHOLDS = (0.9, 0.5)


def box_corners(center: np.ndarray, size: np.ndarray, yaw: float) -> np.ndarray:
    """The 8 corners of a 3D box, ndarray[8, 3]: bottom 4 then top 4 (order of ``Primitives.corners``)."""
    foot = footprint(center, size, yaw)
    z0, z1 = center[2] - size[2] / 2, center[2] + size[2] / 2
    return np.concatenate([np.c_[foot, np.full(4, z0)], np.c_[foot, np.full(4, z1)]])


def truncation(rect: np.ndarray, width: int, height: int) -> np.ndarray:
    """Fraction of each rectangle (u1, v1, u2, v2) (ndarray[K, 4], NaN rows = behind the camera) outside the image."""
    area = (rect[:, 2] - rect[:, 0]) * (rect[:, 3] - rect[:, 1])
    iw = np.clip(np.minimum(rect[:, 2], width) - np.maximum(rect[:, 0], 0), 0, None)
    ih = np.clip(np.minimum(rect[:, 3], height) - np.maximum(rect[:, 1], 0), 0, None)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = 1.0 - iw * ih / area
    return np.where(np.isfinite(out) & (area > 0), np.clip(out, 0.0, 1.0), 1.0)


def occlusion_level(visible_fraction: np.ndarray, visible_pixels: np.ndarray) -> np.ndarray:
    """KITTI occlusion level 0-3 from visible fractions and visible pixel counts (ndarray[K] each)."""
    full, part = OCCLUSION_THRESHOLDS
    level = np.where(visible_fraction >= full, 0, np.where(visible_fraction >= part, 1, 2))
    return np.where(visible_pixels > 0, level, 3).astype(np.int64)


def visible_boxes(instance_map: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel count ndarray[count] and extent (u1, v1, u2, v2) ndarray[count, 4] (NaN when none) of instances 0..count-1."""
    h, w = instance_map.shape
    flat = instance_map.ravel()
    px = np.flatnonzero(flat >= 0)
    ids = flat[px]
    pixels = np.bincount(ids, minlength=count)[:count]
    u, v = px % w, px // w
    lo_u, lo_v = np.full(count, w), np.full(count, h)
    hi_u, hi_v = np.full(count, -1), np.full(count, -1)
    np.minimum.at(lo_u, ids, u)
    np.minimum.at(lo_v, ids, v)
    np.maximum.at(hi_u, ids, u)
    np.maximum.at(hi_v, ids, v)
    box = np.stack([lo_u, lo_v, hi_u + 1, hi_v + 1], axis=1).astype(np.float64)
    box[pixels == 0] = np.nan
    return pixels, box


def _attributes(kind: str) -> tuple[str, ...]:
    return {"Cyclist": ("cycle.with_rider",), "Pedestrian": ("pedestrian.moving",)}.get(kind, ("vehicle.parked",))


def make_labels(scene: Scene, view: CameraView, object_points: np.ndarray) -> tuple[ObjectLabel, ...]:
    """Labels of the labelled objects seen by ``view``'s camera, in instance order.

    Args:
        scene: the scene rendered into ``view``.
        view: the rendered view (instance map and unoccluded silhouette sizes).
        object_points (ndarray[O] int): LiDAR returns per object.
    """
    cam = view.camera
    objects = [o for o in scene.objects if o.labelled]
    if not objects:
        return ()
    ids = np.array([o.instance for o in objects])
    corners = np.stack([box_corners(o.center, o.size, o.yaw) for o in objects])
    rect = projected_bounds(corners, cam)
    trunc = truncation(rect, cam.width, cam.height)
    pixels, vis_box = visible_boxes(view.instance_map, len(scene.objects))
    sil = view.silhouette_pixels
    out = []
    for j, obj in enumerate(objects):
        k = int(ids[j])
        if sil[k] == 0:
            continue  # nothing of it inside this image, even unoccluded
        vis = int(pixels[k])
        frac = vis / int(sil[k])
        if vis > 0:
            box = vis_box[k]
        else:
            r = rect[j]
            box = np.array([max(r[0], 0.0), max(r[1], 0.0), min(r[2], cam.width), min(r[3], cam.height)])
        out.append(ObjectLabel(
            kind=obj.kind, center=obj.center, size=obj.size, yaw=obj.yaw, box2d=box,
            truncation=float(trunc[j]), occlusion=int(occlusion_level(np.array([frac]), np.array([vis]))[0]),
            num_lidar_points=int(object_points[k]), visible_in_image=vis > 0, attributes=_attributes(obj.kind),
            instance=k, visible_fraction=float(min(frac, 1.0)) if math.isfinite(frac) else 0.0,
        ))
    return tuple(out)

"""Proposals as result files: KITTI label lines and JSON records (``ragno predict``).

A proposal is an axis-aligned BEV square (centre x, y and side s in the LiDAR frame; PAPER.md's
decision on squares). KITTI's label format wants a 3D box in the camera frame, so each square
becomes a cuboid (``proposal_cuboids``):

* footprint: the square itself, ``l = w = s``, ``rotation_y = 0`` (a square has no heading; in the
  LiDAR frame this is ``yaw = -pi/2``, which ``camera_to_lidar_boxes`` gives back when reading);
* height: a per-class prior (``predict.height``; default KITTI's training means, Car 1.53,
  Pedestrian 1.76, Cyclist 1.74 m);
* bottom: on the ground under the square, estimated as a low quantile (``ground.quantile``) of the
  heights of the frame's points inside the square when it holds at least ``ground.min_points``
  points, else ``ground.fallback_z`` (KITTI: the Velodyne sits 1.73 m above the road);
* ``truncated = -1``, ``occluded = -1``: what KITTI result files carry (the devkit ignores both for
  detections; OpenPCDet writes the same);
* ``alpha``: the observation angle from the location, ``rotation_y - atan2(x, z)``;
* 2D box: the projection of the cuboid, cut at the camera's near plane, clipped to the image
  (a cuboid wholly outside the image gets a box of zero width or height on the image border).

A second stage's proposals (``refine=points``: ``Proposals.box``) carry oriented 3D boxes; those are
the cuboids as they are (their own height, bottom and ``rotation_y``), the rest is the same.

The camera frame is the one KITTI labels use: ``KittiCalib.velo_to_rect`` (KITTI and synthetic data,
the rectified camera) or ``NuScenesCalib.f_to_camera`` (nuScenes: that camera's own frame, which has
no rectification).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import torch
from torch import Tensor

from ragno.data.kitti import KittiCalib, KittiObject, format_label_line, lidar_to_camera_boxes
from ragno.data.nuscenes import NuScenesCalib
from ragno.errors import ConfigError, DataError
from ragno.geometry import box_corners
from ragno.models.decode import Proposals
from ragno.structures import Boxes, FrameInfo

#: KITTI's mean object heights (m) on the training set: the default height prior.
KITTI_HEIGHTS: Mapping[str, float] = {"Car": 1.53, "Pedestrian": 1.76, "Cyclist": 1.74}
#: KITTI result files: truncation and occlusion are not estimated.
RESULT_TRUNCATED = -1.0
RESULT_OCCLUDED = -1
#: The 12 edges of a cuboid, as pairs of ``box_corners`` indices (bottom face, top face, uprights).
CUBOID_EDGES = torch.tensor(
    [[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]], dtype=torch.long
)
#: Camera depth (m) at which cuboids are cut before projection.
NEAR_PLANE = 0.1


@dataclass(frozen=True)
class GroundEstimate:
    """How the bottom of a proposal's cuboid is placed (module docstring).

    Attributes:
        fallback_z: ground height (m, LiDAR frame) where a square holds too few points.
        quantile: the quantile of the points' z inside the square taken as the ground, in [0, 1].
        min_points: fewest points inside the square for the estimate to be used.
    """

    fallback_z: float = -1.73
    quantile: float = 0.05
    min_points: int = 3

    def __post_init__(self) -> None:
        if not 0.0 <= float(self.quantile) <= 1.0:
            raise ConfigError(f"ground.quantile must be in [0, 1], got {self.quantile}")
        if int(self.min_points) < 1:
            raise ConfigError(f"ground.min_points must be at least 1, got {self.min_points}")


@dataclass(frozen=True)
class _CameraFrame:
    """The one attribute of a calibration that ``lidar_to_camera_boxes`` reads."""

    velo_to_rect: Tensor


def camera_transform(info: FrameInfo) -> Tensor:
    """LiDAR -> the camera frame KITTI labels are written in (x right, y down, z forward), Tensor[4, 4] float64.

    Raises:
        DataError: the frame's calibration is neither a ``KittiCalib`` nor a ``NuScenesCalib``.
    """
    calib = info.calib
    if isinstance(calib, KittiCalib):
        return calib.velo_to_rect
    if isinstance(calib, NuScenesCalib):
        return calib.f_to_camera.to(torch.float64)
    raise DataError(
        f"{info.dataset} frame {info.frame_id}: predictions are written as KITTI labels from a KITTI or nuScenes "
        f"calibration, but this dataset's calibration is {type(calib).__name__}"
    )


def class_heights(classes: Sequence[str], heights: Mapping[str, float]) -> Tensor:
    """The height prior of each class, Tensor[C] (m).

    Raises:
        ConfigError: a class without an entry in ``heights`` (named as the ``height`` option).
    """
    missing = [c for c in classes if c not in heights]
    if missing:
        raise ConfigError(f"height has no entry for class(es) {missing} of the checkpoint (add height.{missing[0]}=METRES)")
    bad = {c: heights[c] for c in classes if not float(heights[c]) > 0}
    if bad:
        raise ConfigError(f"height must be positive for every class, got {bad}")
    return torch.tensor([float(heights[c]) for c in classes], dtype=torch.float32)


def ground_under_squares(points: Tensor, center: Tensor, side: Tensor, ground: GroundEstimate) -> Tensor:
    """Ground height under each square, Tensor[K] (m, LiDAR frame).

    Args:
        points (Tensor[P, >=3]): the frame's points (LiDAR frame).
        center (Tensor[K, 2]), side (Tensor[K]): the squares.
        ground: quantile, minimum count and fallback (``GroundEstimate``).
    """
    k = center.shape[0]
    if k == 0 or points.shape[0] == 0:
        return torch.full((k,), float(ground.fallback_z))
    xyz = points[:, :3].float()
    half = side.float()[:, None] / 2
    d = (xyz[None, :, :2] - center.float()[:, None, :]).abs()  # [K, P, 2]
    inside = (d[..., 0] <= half) & (d[..., 1] <= half)
    n = inside.sum(dim=1)
    z = torch.where(inside, xyz[None, :, 2], torch.full_like(d[..., 0], math.inf)).sort(dim=1).values
    rank = (float(ground.quantile) * (n - 1).clamp(min=0).float()).floor().long()
    est = z.gather(1, rank[:, None])[:, 0]
    return torch.where(n >= int(ground.min_points), est, torch.full_like(est, float(ground.fallback_z)))


def box_cuboids(proposals: Proposals) -> Boxes:
    """A second stage's boxes (``Proposals.box``) as ``Boxes`` with the proposals' scores and labels.

    Raises:
        ValueError: proposals without boxes (the RPN's squares: ``proposal_cuboids``).
    """
    if proposals.box is None:
        raise ValueError("these proposals have no boxes (a model without a second stage): use proposal_cuboids")
    b = proposals.box.float()
    return Boxes.create(b[:, :3], b[:, 3:6], b[:, 6], proposals.label, score=proposals.score)


def proposal_cuboids(proposals: Proposals, points: Tensor, heights: Tensor, ground: GroundEstimate) -> Boxes:
    """The cuboid of each proposal (module docstring), LiDAR frame, ``yaw = -pi/2``, with scores and labels;
    for proposals with a second stage's boxes (``Proposals.box``), those boxes.

    Args:
        proposals: K squares of one frame.
        points (Tensor[P, >=3]): the frame's points, for the ground under each square.
        heights (Tensor[C]): height prior of each class (``class_heights``).

    Returns:
        ``Boxes`` of K cuboids (``box2d`` NaN until ``image_boxes`` fills it).
    """
    k = len(proposals)
    if proposals.box is not None:  # a second stage's oriented boxes are the cuboids themselves
        return box_cuboids(proposals)
    h = heights[proposals.label]
    bottom = ground_under_squares(points, proposals.center, proposals.side, ground)
    center = torch.cat([proposals.center.float(), (bottom + h / 2)[:, None]], dim=1)
    s = proposals.side.float()
    size = torch.stack([s, s, h], dim=1)
    return Boxes.create(center, size, torch.full((k,), -math.pi / 2), proposals.label, score=proposals.score)


def cuboid_edges(boxes: Boxes, lidar_to_image: Tensor, near: float = NEAR_PLANE) -> tuple[Tensor, Tensor, Tensor]:
    """The 12 edges of each cuboid in pixels, each cut at the camera's near plane.

    Args:
        boxes: K cuboids (LiDAR frame).
        lidar_to_image (Tensor[3, 4]): the frame's projection.
        near: camera depth (m) at which edges are cut.

    Returns:
        start (Tensor[K, 12, 2]), end (Tensor[K, 12, 2]): end points (u, v) in pixels (not clipped to the image).
        visible (Tensor[K, 12], bool): some of the edge lies in front of the near plane (start, end meaningless otherwise).
    """
    corners = box_corners(boxes.center, boxes.size, boxes.yaw).to(torch.float64)  # [K, 8, 3]
    P = lidar_to_image.to(torch.float64)
    hom = corners @ P[:, :3].T + P[:, 3]  # [K, 8, 3]: (u d, v d, d)
    a, b = hom[:, CUBOID_EDGES[:, 0]], hom[:, CUBOID_EDGES[:, 1]]  # [K, 12, 3]
    da, db = a[..., 2:], b[..., 2:]
    visible = (da[..., 0] > near) | (db[..., 0] > near)
    # Replace the end point behind the near plane by the edge's crossing of that plane (P is linear).
    t = ((near - da) / (db - da).where((db - da).abs() > 1e-12, torch.ones_like(da))).clamp(0, 1)
    cross = a + t * (b - a)
    a = torch.where(da > near, a, cross)
    b = torch.where(db > near, b, cross)

    def pixels(h: Tensor) -> Tensor:
        return (h[..., :2] / h[..., 2:].clamp(min=near)).float()

    return pixels(a), pixels(b), visible


def image_boxes(boxes: Boxes, lidar_to_image: Tensor, image_hw: tuple[int, int], near: float = NEAR_PLANE) -> Tensor:
    """2D boxes (left, top, right, bottom), Tensor[K, 4] px: the cuboids' projections clipped to the image.

    Coordinates are clipped to ``[0, W - 1] x [0, H - 1]`` as KITTI's own labels are. A cuboid wholly
    behind the near plane gets ``(0, 0, 0, 0)``.
    """
    k = len(boxes)
    if k == 0:
        return torch.zeros(0, 4)
    start, end, visible = cuboid_edges(boxes, lidar_to_image, near)
    uv = torch.cat([start, end], dim=1)  # [K, 24, 2]
    ok = torch.cat([visible, visible], dim=1)[..., None]
    lo = torch.where(ok, uv, torch.full_like(uv, math.inf)).amin(dim=1)
    hi = torch.where(ok, uv, torch.full_like(uv, -math.inf)).amax(dim=1)
    h, w = image_hw
    limit = torch.tensor([w - 1, h - 1], dtype=torch.float32)
    box = torch.cat([torch.minimum(lo.clamp(min=0), limit), torch.minimum(hi.clamp(min=0), limit)], dim=1)
    return torch.where(visible.any(dim=1, keepdim=True), box, torch.zeros_like(box))


def kitti_objects(boxes: Boxes, classes: Sequence[str], lidar_to_camera: Tensor) -> list[KittiObject]:
    """The KITTI label objects of cuboids (``proposal_cuboids`` with ``box2d`` from ``image_boxes``).

    Args:
        boxes: K cuboids; ``label`` indexes ``classes``, ``score`` is written as the detection score.
        lidar_to_camera (Tensor[4, 4]): ``camera_transform`` of the frame.
    """
    if len(boxes) == 0:
        return []
    location, dims, rotation_y, alpha = lidar_to_camera_boxes(boxes.center, boxes.size, boxes.yaw, _CameraFrame(lidar_to_camera))
    rows = torch.cat([alpha[:, None], boxes.box2d.double(), dims, location, rotation_y[:, None], boxes.score.double()[:, None]], 1)
    objects = []
    for label, r in zip(boxes.label.tolist(), rows.tolist()):  # one record per proposal
        objects.append(
            KittiObject(
                type=classes[label],
                truncated=RESULT_TRUNCATED,
                occluded=RESULT_OCCLUDED,
                alpha=r[0],
                bbox=(r[1], r[2], r[3], r[4]),
                h=r[5],
                w=r[6],
                l=r[7],
                location=(r[8], r[9], r[10]),
                rotation_y=r[11],
                score=r[12],
            )
        )
    return objects


#: Decimals of the geometric fields of the result files ``ragno predict`` writes: 4, OpenPCDet's result
#: files' precision (KITTI's labels have 2, which moves a square by up to 7 mm). The score is written with
#: 9 significant digits, the network's float32 score exactly: rounded scores tie, and ties re-rank
#: detections (a one-epoch network's scores all round to 0.100000), so ``ragno eval results=`` on the
#: files would not give the checkpoint's AP.
DECIMALS = 4


def label_text(objects: Sequence[KittiObject]) -> str:
    """A result file's text: one ``format_label_line`` per object ("" when there are none)."""
    return "".join(format_label_line(o, DECIMALS, None) + "\n" for o in objects)


def _as_written(v: float, decimals: int | None = DECIMALS) -> float:
    """``v`` as a result file holds it (``format_label_line``: ``decimals`` decimals, None: 9 significant digits)."""
    return float(f"{v:.9g}") if decimals is None else float(f"{v:.{decimals}f}")


def kitti_record(obj: KittiObject) -> dict[str, Any]:
    """The fields of a label line as JSON, with the values the result file holds (``DECIMALS``)."""
    return {
        "type": obj.type,
        "truncated": _as_written(obj.truncated, 2),
        "occluded": int(obj.occluded),
        "alpha": _as_written(obj.alpha),
        "bbox": [_as_written(v) for v in obj.bbox],
        "dimensions": [_as_written(v) for v in (obj.h, obj.w, obj.l)],
        "location": [_as_written(v) for v in obj.location],
        "rotation_y": _as_written(obj.rotation_y),
        "score": _as_written(obj.score if obj.score is not None else 1.0, None),
    }


def proposal_records(cuboids: Boxes, objects: Sequence[KittiObject], classes: Sequence[str]) -> list[dict[str, Any]]:
    """One JSON record per proposal: class, score, square (centre x, y, side), cuboid (z, height), KITTI fields.

    Args:
        cuboids: the K cuboids of ``proposal_cuboids``; objects: their K ``kitti_objects``.
    """
    rows = torch.cat([cuboids.score[:, None], cuboids.center, cuboids.size[:, [0, 2]]], dim=1).double().tolist()
    return [
        {
            "class": classes[label],
            "score": round(r[0], 6),
            "center": [round(r[1], 4), round(r[2], 4)],
            "side": round(r[4], 4),
            "z": round(r[3], 4),
            "height": round(r[5], 4),
            "kitti": kitti_record(obj),
        }
        for label, r, obj in zip(cuboids.label.tolist(), rows, objects)
    ]

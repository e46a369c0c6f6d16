"""KITTI 3D object detection reader: one ``Sample`` per frame of an ImageSets split.

Layout::

    ROOT/{training,testing}/velodyne/<id>.bin   float32 x, y, z, reflectance, laser row after row
    ROOT/{training,testing}/image_2/<id>.png    left colour camera (image_3: right)
    ROOT/{training,testing}/calib/<id>.txt      P0-P3, R0_rect, Tr_velo_to_cam, Tr_imu_to_velo
    ROOT/training/label_2/<id>.txt              one object per line (absent for testing/)
    ROOT/ImageSets/<split>.txt                  frame ids, one a line

Labels live in the rectified camera frame (x right, y down, z forward): ``location`` is the centre
of the box's BOTTOM face, ``rotation_y`` the heading around the camera's y axis. ``Boxes`` live in
the LiDAR frame with the GEOMETRIC centre, size (l, w, h) and ``yaw = -rotation_y - pi/2``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import torch
from torch import Tensor

from ragno.data.io import read_image, read_point_file, read_text
from ragno.data.layers import METHODS, recover_layers
from ragno.errors import ConfigError, DataError
from ragno.structures import CLASSES, IGNORE, Boxes, FrameInfo, Sample

#: KITTI type -> class name; every other type (Truck, Tram, Misc, Person_sitting, ...) is IGNORE.
DEFAULT_CLASS_MAP: Mapping[str, str] = {"Car": "Car", "Van": "Car", "Pedestrian": "Pedestrian", "Cyclist": "Cyclist"}
DONTCARE = "DontCare"
CAMERAS: Mapping[str, str] = {"image_2": "P2", "image_3": "P3"}
_CALIB_SHAPES: Mapping[str, tuple[int, int]] = {
    "P0": (3, 4), "P1": (3, 4), "P2": (3, 4), "P3": (3, 4),
    "R0_rect": (3, 3), "Tr_velo_to_cam": (3, 4), "Tr_imu_to_velo": (3, 4),
}  # fmt: skip


def normalize_angle(a: Tensor) -> Tensor:
    """Angles (rad) wrapped into [-pi, pi)."""
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


def _homogeneous(m: Tensor) -> Tensor:
    """A 3x3 or 3x4 matrix as a 4x4 one (Tensor[4, 4] float64)."""
    out = torch.eye(4, dtype=torch.float64)
    out[: m.shape[0], : m.shape[1]] = m
    return out


@dataclass(frozen=True)
class KittiCalib:
    """One frame's calibration; every matrix Tensor float64.

    Attributes:
        P0, P1, P2, P3 (Tensor[3, 4]): rectified camera projections (px); P2 = left colour, P3 = right.
        R0_rect (Tensor[3, 3]): reference camera -> rectified camera rotation.
        Tr_velo_to_cam (Tensor[3, 4]): LiDAR -> reference camera (m).
        Tr_imu_to_velo (Tensor[3, 4]): IMU -> LiDAR (m).
    """

    P0: Tensor
    P1: Tensor
    P2: Tensor
    P3: Tensor
    R0_rect: Tensor
    Tr_velo_to_cam: Tensor
    Tr_imu_to_velo: Tensor

    @property
    def velo_to_rect(self) -> Tensor:
        """LiDAR -> rectified camera, Tensor[4, 4]: ``R0_rect @ Tr_velo_to_cam``."""
        return _homogeneous(self.R0_rect) @ _homogeneous(self.Tr_velo_to_cam)

    @property
    def rect_to_velo(self) -> Tensor:
        """Rectified camera -> LiDAR, Tensor[4, 4], the inverse of ``velo_to_rect``."""
        return torch.linalg.inv(self.velo_to_rect)

    def lidar_to_image(self, camera: str = "image_2") -> Tensor:
        """LiDAR -> homogeneous pixels of ``camera`` ("image_2" or "image_3"), Tensor[3, 4]: ``P @ R0 @ Tr``."""
        if camera not in CAMERAS:
            raise ValueError(f"camera must be one of {list(CAMERAS)}, got {camera!r}")
        return getattr(self, CAMERAS[camera]) @ self.velo_to_rect


def parse_calib(path: str | Path) -> KittiCalib:
    """Read a KITTI ``calib/<id>.txt`` (lines ``KEY: v1 v2 ...``).

    Raises:
        DataError: missing file, a line without ``:``, a non-number, a missing key, or a key with
            the wrong number of values (the message names the file and the key).
    """
    values: dict[str, list[float]] = {}
    for n, line in enumerate(read_text(path, "calibration").splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        if not sep:
            raise DataError(f"{path}:{n}: calibration line has no 'KEY:' ({line.strip()[:40]!r})")
        try:
            values[key.strip()] = [float(v) for v in rest.split()]
        except ValueError:
            raise DataError(f"{path}:{n}: calibration key {key.strip()!r} has a value that is not a number") from None
    mats: dict[str, Tensor] = {}
    for key, shape in _CALIB_SHAPES.items():
        if key not in values:
            raise DataError(f"{path}: calibration key {key!r} is missing")
        v = values[key]
        if len(v) != shape[0] * shape[1]:
            raise DataError(f"{path}: calibration key {key!r} has {len(v)} values, expected {shape[0] * shape[1]}")
        mats[key] = torch.tensor(v, dtype=torch.float64).reshape(shape)
    return KittiCalib(**mats)


@dataclass(frozen=True)
class KittiObject:
    """One line of a KITTI label file, every field.

    Attributes:
        type: "Car", "Van", "Pedestrian", ..., "DontCare".
        truncated: fraction of the object outside the image, [0, 1] (-1 for DontCare).
        occluded: 0 fully visible, 1 partly, 2 largely occluded, 3 unknown (-1 for DontCare).
        alpha: observation angle (rad), [-pi, pi].
        bbox: image box (left, top, right, bottom) in pixels.
        h, w, l: height, width, length (m).
        location: bottom-face centre (x, y, z) in the rectified camera frame (m).
        rotation_y: heading around the camera's y axis (rad), [-pi, pi].
        score: detection confidence (result files only), else None.
    """

    type: str
    truncated: float
    occluded: int
    alpha: float
    bbox: tuple[float, float, float, float]
    h: float
    w: float
    l: float  # noqa: E741 (KITTI's name)
    location: tuple[float, float, float]
    rotation_y: float
    score: float | None = None


def _parse_label_line(fields: list[str]) -> KittiObject:
    if len(fields) not in (15, 16):
        raise ValueError(f"has {len(fields)} fields, expected 15 (or 16 with a score)")
    f = [float(v) for v in fields[1:]]
    if not f[1].is_integer():
        raise ValueError(f"occluded {fields[2]!r} is not an integer")
    return KittiObject(
        type=fields[0],
        truncated=f[0],
        occluded=int(f[1]),
        alpha=f[2],
        bbox=(f[3], f[4], f[5], f[6]),
        h=f[7],
        w=f[8],
        l=f[9],
        location=(f[10], f[11], f[12]),
        rotation_y=f[13],
        score=f[14] if len(f) == 15 else None,
    )


def parse_label_file(path: str | Path) -> list[KittiObject]:
    """Read a KITTI ``label_2/<id>.txt``; empty lines are skipped.

    Raises:
        DataError: missing file, or a malformed line (the message names the file and the line).
    """
    objects = []
    for n, line in enumerate(read_text(path, "label").splitlines(), start=1):
        if not line.strip():
            continue
        try:
            objects.append(_parse_label_line(line.split()))
        except ValueError as e:
            raise DataError(f"{path}:{n}: malformed label line ({e}): {line.strip()[:80]!r}") from None
    return objects


def format_label_line(obj: KittiObject, decimals: int = 2, score_decimals: int | None = 4) -> str:
    """One label line, by default with KITTI's precision (2 decimals, as the official files) and the
    score, when present, with 4 decimals so that detections stay ranked; ``score_decimals=None``
    writes the score with 9 significant digits, which give a float32 score back exactly (result files,
    ``ragno.evaluation.export``). ``parse_label_file`` reads it back."""
    vals = [obj.truncated, obj.occluded, obj.alpha, *obj.bbox, obj.h, obj.w, obj.l, *obj.location, obj.rotation_y]
    d = int(decimals)
    text = f"{obj.type} {vals[0]:.2f} {int(vals[1])} " + " ".join(f"{v:.{d}f}" for v in vals[2:])
    if obj.score is None:
        return text
    return text + (f" {obj.score:.9g}" if score_decimals is None else f" {obj.score:.{int(score_decimals)}f}")


def camera_to_lidar_boxes(
    location: Tensor, dimensions: Tensor, rotation_y: Tensor, calib: KittiCalib
) -> tuple[Tensor, Tensor, Tensor]:
    """KITTI camera boxes -> LiDAR boxes.

    Args:
        location (Tensor[N, 3]): bottom-face centre in the rectified camera frame (m).
        dimensions (Tensor[N, 3]): h, w, l (m).
        rotation_y (Tensor[N]): rad.

    Returns:
        center (Tensor[N, 3], float32): geometric centre in the LiDAR frame (m).
        size (Tensor[N, 3], float32): l, w, h (m).
        yaw (Tensor[N], float32): ``-rotation_y - pi/2`` in [-pi, pi).
    """
    loc = location.to(torch.float64).reshape(-1, 3)
    h, w, l = dimensions.to(torch.float64).reshape(-1, 3).unbind(1)
    centre_rect = torch.stack([loc[:, 0], loc[:, 1] - h / 2, loc[:, 2]], dim=1)  # camera y points down
    T = calib.rect_to_velo
    center = centre_rect @ T[:3, :3].T + T[:3, 3]
    yaw = normalize_angle(-rotation_y.to(torch.float64).reshape(-1) - math.pi / 2)
    return center.float(), torch.stack([l, w, h], dim=1).float(), yaw.float()


def lidar_to_camera_boxes(
    center: Tensor, size: Tensor, yaw: Tensor, calib: KittiCalib
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """LiDAR boxes -> KITTI camera boxes (the inverse of ``camera_to_lidar_boxes``), for writing labels.

    Args:
        center (Tensor[N, 3]): geometric centre in the LiDAR frame (m). size (Tensor[N, 3]): l, w, h.
        yaw (Tensor[N]): rad.

    Returns:
        location (Tensor[N, 3], float64): bottom-face centre in the rectified camera frame (m).
        dimensions (Tensor[N, 3], float64): h, w, l (m).
        rotation_y (Tensor[N], float64): ``-yaw - pi/2`` in [-pi, pi).
        alpha (Tensor[N], float64): observation angle ``rotation_y - atan2(x, z)`` in [-pi, pi).
    """
    c = center.to(torch.float64).reshape(-1, 3)
    l, w, h = size.to(torch.float64).reshape(-1, 3).unbind(1)
    T = calib.velo_to_rect
    rect = c @ T[:3, :3].T + T[:3, 3]
    location = torch.stack([rect[:, 0], rect[:, 1] + h / 2, rect[:, 2]], dim=1)
    rotation_y = normalize_angle(-yaw.to(torch.float64).reshape(-1) - math.pi / 2)
    alpha = normalize_angle(rotation_y - torch.atan2(location[:, 0], location[:, 2]))
    return location, torch.stack([h, w, l], dim=1), rotation_y, alpha


def objects_to_boxes(
    objects: Sequence[KittiObject],
    calib: KittiCalib,
    classes: Sequence[str] = CLASSES,
    class_map: Mapping[str, str] = DEFAULT_CLASS_MAP,
) -> tuple[Boxes, Tensor]:
    """Label objects -> (LiDAR ``Boxes``, DontCare regions Tensor[D, 4] (u1, v1, u2, v2) px).

    A type mapped by ``class_map`` to one of ``classes`` gets that class index; any other type
    (Truck, Misc, unknown, ...) is an ``IGNORE`` box; ``Boxes.names`` keeps the KITTI types.
    """
    dontcare = torch.tensor([o.bbox for o in objects if o.type == DONTCARE], dtype=torch.float32).reshape(-1, 4)
    objs = [o for o in objects if o.type != DONTCARE]
    if not objs:
        return Boxes.empty(), dontcare
    index = {name: i for i, name in enumerate(classes)}
    f64 = dict(dtype=torch.float64)
    center, size, yaw = camera_to_lidar_boxes(
        torch.tensor([o.location for o in objs], **f64),
        torch.tensor([(o.h, o.w, o.l) for o in objs], **f64),
        torch.tensor([o.rotation_y for o in objs], **f64),
        calib,
    )
    label = torch.tensor([index.get(class_map.get(o.type, ""), IGNORE) for o in objs], dtype=torch.long)
    boxes = Boxes.create(
        center,
        size,
        yaw,
        label,
        box2d=torch.tensor([o.bbox for o in objs], dtype=torch.float32),
        names=tuple(o.type for o in objs),
        truncated=torch.tensor([o.truncated for o in objs]),
        occluded=torch.tensor([o.occluded for o in objs], dtype=torch.long),
        score=torch.tensor([1.0 if o.score is None else o.score for o in objs]),
    )
    return boxes, dontcare


def is_split_file(split: str) -> bool:
    """Whether a split value is a path to a split file (it holds "/" or ends in ".txt"), not an ImageSets name."""
    return "/" in split or split.endswith(".txt")


def read_split(path: str | Path) -> list[str]:
    """Frame ids of an ImageSets file, one a line, empty lines ignored."""
    return [line.strip() for line in read_text(path, "split").splitlines() if line.strip()]


class KittiReader:
    """Frames of one KITTI split as ``Sample``.

    Args:
        root: the KITTI folder (holds ``training/``, ``testing/``, ``ImageSets/``).
        split: name of a file in ``ROOT/ImageSets`` ("train", "val", "trainval", "test", any list)
            or a path to a split file (a value holding "/" or ending in ".txt").
        subset: "training" or "testing"; default "testing" for split "test", else "training".
        classes: class names in heatmap channel order.
        class_map: KITTI type -> class name (each a member of ``classes``); default Car, Van -> Car,
            Pedestrian, Cyclist.
        camera: "image_2" (left colour, P2) or "image_3" (right colour, P3).
        layer_method: "auto", "order" or "elevation" (``ragno.data.layers.recover_layers``).
        num_layers: lasers of the sensor (HDL-64E: 64).

    Raises:
        DataError: missing root or split file.
        ConfigError: a bad option (named as ``data.<option>``).
    """

    def __init__(
        self,
        root: str | Path,
        split: str = "train",
        subset: str | None = None,
        classes: Sequence[str] = CLASSES,
        class_map: Mapping[str, str] | None = None,
        camera: str = "image_2",
        layer_method: str = "auto",
        num_layers: int = 64,
    ) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise DataError(f"{self.root}: KITTI root folder not found")
        split_path = Path(split) if is_split_file(split) else self.root / "ImageSets" / f"{split}.txt"
        if not split_path.is_file():
            raise DataError(f"{split_path}: KITTI split file not found (data.splits / split={split!r})")
        if subset is None:
            subset = "testing" if split_path.stem == "test" else "training"
        if subset not in ("training", "testing"):
            raise ConfigError(f"data.subset must be 'training' or 'testing', got {subset!r}")
        if camera not in CAMERAS:
            raise ConfigError(f"data.camera must be one of {list(CAMERAS)}, got {camera!r}")
        if layer_method not in METHODS:
            raise ConfigError(f"data.layer_method must be one of {list(METHODS)}, got {layer_method!r}")
        self.classes = tuple(classes)
        self.class_map = dict(DEFAULT_CLASS_MAP if class_map is None else class_map)
        bad = {t: c for t, c in self.class_map.items() if c not in self.classes}
        if bad:
            raise ConfigError(f"data.class_map maps {bad} to names that are not in data.classes {list(self.classes)}")
        self.split_path = split_path
        self.subset_dir = self.root / subset
        self.camera = camera
        self.layer_method = layer_method
        self.num_layers = int(num_layers)
        self.frame_ids: list[str] = read_split(split_path)
        self.has_labels = (self.subset_dir / "label_2").is_dir()

    def __len__(self) -> int:
        return len(self.frame_ids)

    def files(self, frame_id: str) -> dict[str, str]:
        """The files of one frame, by role ("velodyne", "image", "calib", and "label" when labelled)."""
        d = self.subset_dir
        out = {
            "velodyne": d / "velodyne" / f"{frame_id}.bin",
            "image": d / self.camera / f"{frame_id}.png",
            "calib": d / "calib" / f"{frame_id}.txt",
        }
        if self.has_labels:
            out["label"] = d / "label_2" / f"{frame_id}.txt"
        return {k: str(v) for k, v in out.items()}

    def labels(self, frame_id: str, calib: KittiCalib) -> tuple[list[KittiObject], Boxes, Tensor]:
        """A labelled frame's label-file objects and, from them, its LiDAR ``Boxes`` and DontCare
        regions (``objects_to_boxes`` with the reader's classes): no scan or image is read."""
        objects = parse_label_file(self.files(frame_id)["label"])
        boxes, dontcare = objects_to_boxes(objects, calib, self.classes, self.class_map)
        return objects, boxes, dontcare

    def __getitem__(self, index: int) -> Sample:
        if not -len(self) <= index < len(self):
            raise IndexError(f"frame index {index} out of range for {len(self)} frames of {self.split_path}")
        frame_id = self.frame_ids[index]
        files = self.files(frame_id)
        calib = parse_calib(files["calib"])
        image = read_image(files["image"])
        points, n_nonfinite = read_point_file(files["velodyne"], 4)
        try:
            layer = recover_layers(points, self.num_layers, self.layer_method)
        except DataError as e:
            raise DataError(f"{files['velodyne']}: {e}") from None
        if self.has_labels:
            _, boxes, dontcare = self.labels(frame_id, calib)
        else:
            boxes, dontcare = Boxes.empty(), torch.zeros(0, 4)
        info = FrameInfo(
            dataset="kitti",
            frame_id=frame_id,
            files=files,
            camera=self.camera,
            calib=calib,
            image_size=(int(image.shape[0]), int(image.shape[1])),
        )
        return Sample(
            points=points,
            layer=layer,
            num_layers=self.num_layers,
            image=image,
            lidar_to_image=calib.lidar_to_image(self.camera),
            boxes=boxes,
            dontcare=dontcare,
            has_labels=self.has_labels,
            info=info,
            dropped={"nonfinite": n_nonfinite},
        )

    def __repr__(self) -> str:
        return f"KittiReader({self.root}, split={self.split_path.stem!r}, {len(self)} frames)"

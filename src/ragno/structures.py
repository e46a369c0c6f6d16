"""Typed records that flow through the pipeline.

reader -> ``Sample`` -> trim / augment (new ``Sample``) -> ``Voxels`` + ``Targets``
-> ``ProcessedSample`` -> collate -> ``Batch``.

Every stage returns a new record (``dataclasses.replace``); nothing is written into a shared dict.

Frames and units
----------------
* LiDAR frame: x forward, y left, z up, metres.
* Image: pixel ``(u, v)``, u to the right, v down, continuous coordinates in which pixel ``(i, j)``
  covers ``[i, i + 1) x [j, j + 1)``.
* ``lidar_to_image`` is the 3x4 matrix that maps homogeneous LiDAR points to homogeneous pixels:
  ``[u*d, v*d, d] = P @ [x, y, z, 1]``. Crops and flips update it, so projecting any kept point with
  the sample's own matrix always lands on the right pixel of the sample's own image.
* Layer (ring) indices: 0 is the topmost laser (highest elevation), ``num_layers - 1`` the lowest.
* BEV maps are indexed ``[..., ix, iy]`` with ``ix`` along x (forward) and ``iy`` along y.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Mapping

import torch
from torch import Tensor

#: Default detection classes of the paper, in heatmap channel order.
CLASSES: tuple[str, ...] = ("Car", "Pedestrian", "Cyclist")
#: Label value of boxes that neither reward nor penalise a detection (other types, unknown types).
IGNORE = -1


def _check_rows(name: str, t: Tensor, n: int, shape: tuple[int, ...]) -> None:
    if t.shape != (n, *shape):
        raise ValueError(f"{name} must have shape {(n, *shape)}, got {tuple(t.shape)}")


@dataclass(frozen=True)
class Boxes:
    """3D boxes in the LiDAR frame.

    Attributes:
        center (Tensor[N, 3]): geometric centre x, y, z (m).
        size (Tensor[N, 3]): length (along the heading), width, height (m).
        yaw (Tensor[N]): heading around z, from the x axis towards y (rad).
        label (Tensor[N], long): class index into the dataset's classes, or ``IGNORE``.
        box2d (Tensor[N, 4]): image box (u1, v1, u2, v2) in pixels of the sample's image
            (KITTI: from the label file; otherwise the projected box), NaN when unknown.
        names (tuple[str, ...]): the dataset's own type name of each box ("Van", "Truck", ...).
        truncated (Tensor[N]): KITTI truncation in [0, 1] (0 when the dataset has none).
        occluded (Tensor[N], long): KITTI occlusion level 0-3 (-1 unknown).
        score (Tensor[N]): detection score (1 for ground truth).
    """

    center: Tensor
    size: Tensor
    yaw: Tensor
    label: Tensor
    box2d: Tensor
    names: tuple[str, ...]
    truncated: Tensor
    occluded: Tensor
    score: Tensor

    def __post_init__(self) -> None:
        n = self.center.shape[0]
        _check_rows("center", self.center, n, (3,))
        _check_rows("size", self.size, n, (3,))
        _check_rows("yaw", self.yaw, n, ())
        _check_rows("label", self.label, n, ())
        _check_rows("box2d", self.box2d, n, (4,))
        _check_rows("truncated", self.truncated, n, ())
        _check_rows("occluded", self.occluded, n, ())
        _check_rows("score", self.score, n, ())
        if len(self.names) != n:
            raise ValueError(f"names must have {n} entries, got {len(self.names)}")

    def __len__(self) -> int:
        return int(self.center.shape[0])

    @staticmethod
    def empty() -> "Boxes":
        return Boxes.create(torch.zeros(0, 3), torch.zeros(0, 3), torch.zeros(0), torch.zeros(0, dtype=torch.long))

    @staticmethod
    def create(
        center: Tensor,
        size: Tensor,
        yaw: Tensor,
        label: Tensor,
        *,
        box2d: Tensor | None = None,
        names: tuple[str, ...] | None = None,
        truncated: Tensor | None = None,
        occluded: Tensor | None = None,
        score: Tensor | None = None,
    ) -> "Boxes":
        """Build boxes, filling the optional fields with their neutral values."""
        n = center.shape[0]
        f = dict(dtype=torch.float32)
        return Boxes(
            center=center.to(**f).reshape(n, 3),
            size=size.to(**f).reshape(n, 3),
            yaw=yaw.to(**f).reshape(n),
            label=label.to(torch.long).reshape(n),
            box2d=box2d.to(**f) if box2d is not None else torch.full((n, 4), float("nan")),
            names=tuple(names) if names is not None else ("",) * n,
            truncated=truncated.to(**f) if truncated is not None else torch.zeros(n),
            occluded=occluded.to(torch.long) if occluded is not None else torch.full((n,), -1, dtype=torch.long),
            score=score.to(**f) if score is not None else torch.ones(n),
        )

    def select(self, keep: Tensor) -> "Boxes":
        """Subset by boolean mask or index tensor."""
        idx = keep.nonzero().flatten() if keep.dtype == torch.bool else keep
        names = tuple(self.names[i] for i in idx.tolist())
        return Boxes(
            center=self.center[idx],
            size=self.size[idx],
            yaw=self.yaw[idx],
            label=self.label[idx],
            box2d=self.box2d[idx],
            names=names,
            truncated=self.truncated[idx],
            occluded=self.occluded[idx],
            score=self.score[idx],
        )

    def replace(self, **changes: Any) -> "Boxes":
        return dataclasses.replace(self, **changes)

    @property
    def diagonal(self) -> Tensor:
        """Side of the axis-aligned BEV square that holds the box at any yaw: sqrt(w^2 + l^2)."""
        return torch.hypot(self.size[:, 0], self.size[:, 1])


@dataclass(frozen=True)
class FrameInfo:
    """Where a sample came from; never used by the model.

    Attributes:
        dataset: "kitti", "nuscenes", ...
        frame_id: KITTI frame name ("000042") or nuScenes "<sample_token>/<CAM_NAME>".
        files: the source files read, by role ("velodyne", "image", "calib", "label", ...).
        camera: camera name (KITTI "image_2", nuScenes "CAM_FRONT", ...).
        calib: the dataset's raw calibration object, for writing results back in its own format.
        image_size: (height, width) of the original image before any crop.
    """

    dataset: str
    frame_id: str
    files: Mapping[str, str] = field(default_factory=dict)
    camera: str = ""
    calib: Any = None
    image_size: tuple[int, int] = (0, 0)


@dataclass(frozen=True)
class Sample:
    """One LiDAR scan with one camera image and its labels.

    Attributes:
        points (Tensor[P, 4], float32): x, y, z (m, LiDAR frame), intensity (reflectance in [0, 1]).
        layer (Tensor[P], long): laser layer of each point, 0 = topmost.
        num_layers: the sensor's number of layers (64 for KITTI's HDL-64E, 32 for nuScenes).
        image (Tensor[H, W, 3], uint8): RGB.
        lidar_to_image (Tensor[3, 4], float64): LiDAR -> homogeneous pixel projection.
        boxes: ground-truth boxes (class boxes and ``IGNORE`` boxes); empty without labels.
        dontcare (Tensor[D, 4]): image regions (u1, v1, u2, v2) where detections are not judged.
        has_labels: False for unlabelled data (KITTI testing): ``boxes`` is then empty by necessity.
        dropped: how many points each stage removed so far, by reason ("nonfinite", "outside_image",
            "trim", "crop", ...), so that nothing is dropped without being counted.
        dropped_boxes: how many boxes (and dontcare regions) each stage removed or turned into
            ``IGNORE``, by reason ("crop_removed", "crop_ignored", "crop_dontcare", ...).
        info: provenance.
    """

    points: Tensor
    layer: Tensor
    num_layers: int
    image: Tensor
    lidar_to_image: Tensor
    boxes: Boxes
    dontcare: Tensor
    has_labels: bool
    info: FrameInfo
    dropped: Mapping[str, int] = field(default_factory=dict)
    dropped_boxes: Mapping[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        p = self.points.shape[0]
        _check_rows("points", self.points, p, (4,))
        _check_rows("layer", self.layer, p, ())
        if self.image.ndim != 3 or self.image.shape[2] != 3 or self.image.dtype != torch.uint8:
            raise ValueError(f"image must be a [H, W, 3] uint8 tensor, got {tuple(self.image.shape)} {self.image.dtype}")
        if self.lidar_to_image.shape != (3, 4):
            raise ValueError(f"lidar_to_image must be 3x4, got {tuple(self.lidar_to_image.shape)}")

    @property
    def image_hw(self) -> tuple[int, int]:
        return int(self.image.shape[0]), int(self.image.shape[1])

    def replace(self, **changes: Any) -> "Sample":
        return dataclasses.replace(self, **changes)

    def keep_points(self, keep: Tensor, reason: str) -> "Sample":
        """Keep the points where ``keep`` (Tensor[P], bool) holds; count the rest under ``reason``."""
        n_drop = int((~keep).sum())
        dropped = dict(self.dropped)
        dropped[reason] = dropped.get(reason, 0) + n_drop
        return dataclasses.replace(self, points=self.points[keep], layer=self.layer[keep], dropped=dropped)


@dataclass(frozen=True)
class Voxels:
    """Non-empty column voxels of one sample (or of a batch, see ``Batch``).

    Attributes:
        features (Tensor[V, 15]): NDT features: mean x, y, z; population covariance
            xx, xy, xz, yy, yz, zz; min x, y, z; max x, y, z (m, m^2).
        num_points (Tensor[V], long): points in the voxel.
        coords (Tensor[V, 2], long): BEV cell (ix, iy) on the input grid.
        main_point (Tensor[V, 3]): the voxel's own point nearest to its mean.
        main_pixel (Tensor[V, 2]): (u, v) projection of the main point in the sample's image (px).
        point_voxel (Tensor[P], long): voxel index of each input point, -1 for points outside the grid.
        grouped (Tensor[V, K, 4] | None): up to K raw points (x, y, z, intensity) per voxel, zero padded,
            for point-based encoders; ``None`` unless requested.
        grouped_mask (Tensor[V, K], bool | None): which rows of ``grouped`` are real points.
        num_outside (int): input points outside the grid's search space (counted, not used).
        num_dropped_group (int): points beyond K that ``grouped`` could not hold (features still use them).
    """

    features: Tensor
    num_points: Tensor
    coords: Tensor
    main_point: Tensor
    main_pixel: Tensor
    point_voxel: Tensor
    grouped: Tensor | None = None
    grouped_mask: Tensor | None = None
    num_outside: int = 0
    num_dropped_group: int = 0

    def __len__(self) -> int:
        return int(self.features.shape[0])


@dataclass(frozen=True)
class Targets:
    """Training targets on the output grid (PAPER.md "Targets and loss").

    Attributes:
        heatmap (Tensor[C, NXo, NYo]): per-class Gaussian heatmaps, exactly 1 at each object's cell.
        regression (Tensor[3, NXo, NYo]): (dx, dy, s) at positive cells, 0 elsewhere;
            dx = x_cell - x, dy = y_cell - y (m), s = sqrt(w^2 + l^2) (m).
        positive (Tensor[NXo, NYo], bool): cells that hold an object centre.
        num_outside (int): class boxes whose centre lies outside the grid (no target, counted).
        ignore (Tensor[NXo, NYo], bool | None): cells inside an ``IGNORE`` box (a truck, a bus, a
            barrier, ...), where the heatmap loss asks for nothing; None: no such cell.
    """

    heatmap: Tensor
    regression: Tensor
    positive: Tensor
    num_outside: int = 0
    ignore: Tensor | None = None


@dataclass(frozen=True)
class ProcessedSample:
    """A sample after voxelisation and target assignment: what the collate function receives."""

    sample: Sample
    voxels: Voxels
    targets: Targets | None


@dataclass
class Batch:
    """A collated mini-batch; tensors are concatenated over samples where counts vary.

    Attributes:
        images (Tensor[B, 3, H, W], float32): RGB in [0, 1], zero-padded to the largest image.
        image_sizes (Tensor[B, 2], long): (height, width) of each real image inside the padding.
        lidar_to_image (Tensor[B, 3, 4]): per-sample projection.
        voxel_features (Tensor[V, 15]): the NDT features of all samples' voxels, concatenated.
        voxel_num_points (Tensor[V], long): points per voxel (>= 1).
        main_pixels (Tensor[V, 2]): each voxel's main point's pixel in its sample's image.
        voxel_coords (Tensor[V, 3], long): (sample index, ix, iy).
        grouped_points (Tensor[V, K, 4] | None): each voxel's first K points (x, y, z, intensity), zero padded.
        grouped_mask (Tensor[V, K] | None): True for a real point of ``grouped_points``.
        heatmap (Tensor[B, C, NXo, NYo] | None): the class heatmap targets, ``None`` without labels.
        regression (Tensor[B, 3, NXo, NYo] | None): the (dx, dy, s) targets, ``None`` without labels.
        positive (Tensor[B, NXo, NYo] | None): the cells with a regression target, ``None`` without labels.
        ignore (Tensor[B, NXo, NYo] bool | None): cells of ``IGNORE`` boxes, no heatmap loss there.
        points (Tensor[P, 4] | None): every sample's points (x, y, z, intensity), concatenated (a
            second stage reads them: ``ragno.models.refine``).
        point_sample (Tensor[P] long | None): the sample of each of ``points``.
        boxes (list): ground-truth boxes per sample.
        dontcare (list): image regions per sample.
        infos (list): provenance per sample.
    """

    images: Tensor
    image_sizes: Tensor
    lidar_to_image: Tensor
    voxel_features: Tensor
    voxel_num_points: Tensor
    voxel_coords: Tensor
    main_pixels: Tensor
    boxes: list[Boxes]
    dontcare: list[Tensor]
    infos: list[FrameInfo]
    grouped_points: Tensor | None = None
    grouped_mask: Tensor | None = None
    heatmap: Tensor | None = None
    regression: Tensor | None = None
    positive: Tensor | None = None
    ignore: Tensor | None = None
    points: Tensor | None = None
    point_sample: Tensor | None = None

    @property
    def size(self) -> int:
        return int(self.images.shape[0])

    def to(self, device: torch.device | str, non_blocking: bool = False) -> "Batch":
        """Move every tensor (boxes included) to ``device``."""

        def mv(x: Any) -> Any:
            if isinstance(x, Tensor):
                return x.to(device, non_blocking=non_blocking)
            if isinstance(x, Boxes):
                return Boxes(**{f.name: mv(getattr(x, f.name)) for f in dataclasses.fields(x)})
            if isinstance(x, list):
                return [mv(v) for v in x]
            return x

        return Batch(**{f.name: mv(getattr(self, f.name)) for f in dataclasses.fields(self)})

    def pin_memory(self) -> "Batch":
        """Called by the DataLoader when ``pin_memory=True``."""
        def pin(x: Any) -> Any:
            return x.pin_memory() if isinstance(x, Tensor) else x

        return Batch(**{f.name: pin(getattr(self, f.name)) for f in dataclasses.fields(self)})

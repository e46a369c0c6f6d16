"""Training augmentation (PAPER.md "Training"): label-focused crop, horizontal flip, colour jitter;
and, beyond the paper, the global rotation and scaling of the LiDAR frame that OpenPCDet and
mmdetection3d apply to every LiDAR training (``augment=global``: for few real frames).

Every stage is a callable ``(Sample, torch.Generator) -> Sample`` that returns a new sample and
takes all its randomness from the generator, so a seeded generator repeats a run exactly.

Geometry stays consistent through ``Sample.lidar_to_image`` (P): a crop with top-left pixel
(u0, v0) is a translation of the pixel frame, ``P' = T(-u0, -v0) @ P``; a horizontal flip mirrors
the image (pixel column i -> W - 1 - i, continuous u -> W - u) and the LiDAR frame (y -> -y,
yaw -> -yaw) and sets ``P' = F @ P @ diag(1, -1, 1, 1)`` with ``F = [[-1, 0, W], [0, 1, 0], [0, 0, 1]]``.
A global rotation by ``a`` about the LiDAR z axis and a scaling by ``s`` about the LiDAR origin
(``p -> s R(a) p``; boxes: centre likewise, size * s, yaw + a) leave the image as it is and set
``P' = P @ [[R(a)^T / s, 0], [0, 1]]``. Either way every kept point, projected with the sample's own
matrix, lands on the same image content as before.
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import cv2
import numpy as np
import torch
from torch import Tensor

from ragno.data.fov import FovFilter
from ragno.errors import ConfigError, DataError
from ragno.geometry import box_corners, in_image, project
from ragno.structures import IGNORE, Boxes, Sample

__all__ = [
    "Augment",
    "ColorJitter",
    "FovFilter",
    "GlobalRotation",
    "GlobalScaling",
    "HorizontalFlip",
    "LabelCrop",
    "crop_sample",
    "flip_sample",
    "image_boxes",
    "jitter_image",
    "label_positions",
    "transform_sample",
]

Stage = Callable[[Sample, torch.Generator], Sample]


def _count(counts: dict[str, int], reason: str, n: int) -> None:
    counts[reason] = counts.get(reason, 0) + int(n)


def _check_prob(name: str, p: float) -> float:
    if not 0.0 <= float(p) <= 1.0:
        raise ConfigError(f"augment option {name} must be a probability in [0, 1], got {p}")
    return float(p)


# ----------------------------------------------------------------------------------------------
# Geometry helpers
# ----------------------------------------------------------------------------------------------


def label_positions(boxes: Boxes, lidar_to_image: Tensor, min_depth: float = 0.1) -> tuple[Tensor, Tensor]:
    """Image position of each box: centre of its ``box2d`` when finite, else its projected 3D centre.

    Args:
        boxes: N boxes. lidar_to_image (Tensor[3, 4]): the sample's projection.
        min_depth: a projected centre nearer than this (m) has no position.

    Returns:
        uv (Tensor[N, 2], float32): pixel position (u, v).
        valid (Tensor[N], bool): the position is finite (and, for projected centres, in front of the camera).
    """
    from2d = torch.isfinite(boxes.box2d).all(dim=1)
    c2d = (boxes.box2d[:, :2] + boxes.box2d[:, 2:]) / 2
    uv3, depth = project(boxes.center, lidar_to_image)
    uv = torch.where(from2d[:, None], c2d, uv3)
    valid = from2d | ((depth > min_depth) & torch.isfinite(uv3).all(dim=1))
    return uv, valid


def image_boxes(boxes: Boxes, lidar_to_image: Tensor, min_depth: float = 0.1) -> Tensor:
    """Image box of each 3D box: its ``box2d`` when finite, else the bounds of its projected corners.

    Returns:
        Tensor[N, 4] (u1, v1, u2, v2) in pixels; NaN where ``box2d`` is unknown and a corner lies
        behind the camera.
    """
    corners = box_corners(boxes.center, boxes.size, boxes.yaw)  # [N, 8, 3]
    uv, depth = project(corners.reshape(-1, 3), lidar_to_image)
    uv, depth = uv.reshape(-1, 8, 2), depth.reshape(-1, 8)
    proj = torch.cat([uv.amin(dim=1), uv.amax(dim=1)], dim=1)
    proj = torch.where((depth > min_depth).all(dim=1, keepdim=True), proj, torch.full_like(proj, math.nan))
    return torch.where(torch.isfinite(boxes.box2d).all(dim=1, keepdim=True), boxes.box2d, proj)


def _shift_clip_regions(regions: Tensor, u0: int, v0: int, w: int, h: int) -> Tensor:
    """Regions (Tensor[N, 4] u1, v1, u2, v2) in a window with top-left (u0, v0), clipped to [0, w] x [0, h]."""
    f = dict(dtype=regions.dtype, device=regions.device)
    out = regions - torch.tensor([u0, v0, u0, v0], **f)
    lo = torch.zeros(4, **f)
    hi = torch.tensor([w, h, w, h], **f)
    return torch.minimum(torch.maximum(out, lo), hi)  # NaN stays NaN


def _has_area(regions: Tensor) -> Tensor:
    """Bool Tensor[N]: u2 > u1 and v2 > v1 (False for NaN)."""
    return (regions[:, 2] > regions[:, 0]) & (regions[:, 3] > regions[:, 1])


def crop_sample(sample: Sample, u0: int, v0: int, width: int, height: int, min_depth: float = 0.1) -> Sample:
    """Crop the window of ``width`` x ``height`` pixels whose top-left pixel is (u0, v0).

    The window must start inside the image (``0 <= u0 < W``, ``0 <= v0 < H``); where it passes the
    right or bottom edge the new image is padded with zeros. Only the part that holds image content
    (``[0, min(width, W - u0)) x [0, min(height, H - v0))``) counts as inside:

    * points projecting elsewhere (or behind the camera) are dropped, counted as ``"crop"``;
    * ``lidar_to_image`` becomes ``T(-u0, -v0) @ P``; ``box2d`` and ``dontcare`` are shifted and
      clipped to the content;
    * a box whose projected 3D centre is outside (or behind the camera) can no longer be a
      training target: it becomes ``IGNORE`` if its image box (``image_boxes``) still overlaps
      the content (counted in ``dropped_boxes["crop_ignored"]`` for class boxes), otherwise it is
      removed (``"crop_removed"``, class and ``IGNORE`` boxes alike);
    * dontcare regions left without area are removed (``"crop_dontcare"``).
    """
    H, W = sample.image_hw
    if not (0 <= u0 < W and 0 <= v0 < H) or width < 1 or height < 1:
        raise DataError(
            f"{sample.info.frame_id}: crop window ({u0}, {v0}, {width} x {height}) "
            f"does not start inside the {W} x {H} image"
        )
    cw, ch = min(width, W - u0), min(height, H - v0)  # extent of real content in the window
    image = sample.image.new_zeros(height, width, 3)
    image[:ch, :cw] = sample.image[v0 : v0 + ch, u0 : u0 + cw]

    T = torch.eye(3, dtype=torch.float64, device=sample.lidar_to_image.device)
    T[0, 2], T[1, 2] = -float(u0), -float(v0)
    P = T @ sample.lidar_to_image.to(torch.float64)

    uv, depth = project(sample.points, P)
    out = sample.keep_points(in_image(uv, depth, (ch, cw), min_depth), "crop")

    boxes = sample.boxes
    counts = dict(sample.dropped_boxes)
    if len(boxes):
        cuv, cdepth = project(boxes.center, P)
        centre_in = in_image(cuv, cdepth, (ch, cw), min_depth)
        overlap = _has_area(_shift_clip_regions(image_boxes(boxes, sample.lidar_to_image, min_depth), u0, v0, cw, ch))
        keep = centre_in | overlap
        to_ignore = ~centre_in & overlap & (boxes.label != IGNORE)
        _count(counts, "crop_ignored", to_ignore.sum())
        _count(counts, "crop_removed", (~keep).sum())
        boxes = boxes.replace(
            label=torch.where(to_ignore, torch.full_like(boxes.label, IGNORE), boxes.label),
            box2d=_shift_clip_regions(boxes.box2d, u0, v0, cw, ch),
        ).select(keep)
    dontcare = _shift_clip_regions(sample.dontcare, u0, v0, cw, ch)
    dc_keep = _has_area(dontcare)
    _count(counts, "crop_dontcare", (~dc_keep).sum())
    return out.replace(image=image, lidar_to_image=P, boxes=boxes, dontcare=dontcare[dc_keep], dropped_boxes=counts)


def _mirror_regions(regions: Tensor, w: int) -> Tensor:
    """Regions (Tensor[N, 4] u1, v1, u2, v2) mirrored left-right in an image of width ``w``."""
    return torch.stack([w - regions[:, 2], regions[:, 1], w - regions[:, 0], regions[:, 3]], dim=1)


def flip_sample(sample: Sample, min_depth: float = 0.1) -> Sample:
    """Mirror the sample left-right: image, points, boxes, ``box2d``, dontcare and ``lidar_to_image``.

    Points and boxes: y -> -y, yaw -> -yaw. Image: column i -> W - 1 - i. Projection:
    ``P' = F @ P @ diag(1, -1, 1, 1)``, ``F = [[-1, 0, W], [0, 1, 0], [0, 0, 1]]`` (u -> W - u).
    Flipping twice gives the sample back. A point projecting exactly onto the left image edge
    (u = 0) would land on u = W, outside; such points (and any that float32 rounding pushes out
    the same way) are dropped as ``"flip"``.
    """
    H, W = sample.image_hw
    f64 = dict(dtype=torch.float64, device=sample.lidar_to_image.device)
    F = torch.tensor([[-1.0, 0.0, W], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], **f64)
    D = torch.diag(torch.tensor([1.0, -1.0, 1.0, 1.0], **f64))
    P = F @ sample.lidar_to_image.to(torch.float64) @ D

    mirror = torch.tensor([1.0, -1.0, 1.0, 1.0], dtype=sample.points.dtype, device=sample.points.device)
    points = sample.points * mirror
    b = sample.boxes
    boxes = b.replace(
        center=b.center * mirror[:3].to(b.center.dtype), yaw=-b.yaw, box2d=_mirror_regions(b.box2d, W)
    )
    flipped = sample.replace(
        image=sample.image.flip(1),
        points=points,
        lidar_to_image=P,
        boxes=boxes,
        dontcare=_mirror_regions(sample.dontcare, W),
    )
    was_in = in_image(*project(sample.points, sample.lidar_to_image), sample.image_hw, min_depth)
    now_in = in_image(*project(points, P), sample.image_hw, min_depth)
    return flipped.keep_points(~(was_in & ~now_in), "flip")


def transform_sample(sample: Sample, angle: float, scale: float = 1.0) -> Sample:
    """Rotate the sample's LiDAR frame by ``angle`` (rad, about z, from x towards y) and scale it by
    ``scale`` about the origin (the sensor): points and boxes move, ``lidar_to_image`` follows, the image,
    ``box2d`` and dontcare stay. Every point keeps its pixel, so nothing is dropped; the sensor stays at
    the origin, so ranges scale by ``scale`` and elevation angles are kept.

    Raises:
        DataError: a scale that is not a finite positive number.
    """
    if not (math.isfinite(scale) and scale > 0.0):
        raise DataError(f"{sample.info.frame_id}: a global scaling needs a finite factor > 0, got {scale}")
    c, s = math.cos(angle), math.sin(angle)
    R = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64, device=sample.points.device)
    A = torch.eye(4, dtype=torch.float64, device=sample.lidar_to_image.device)
    A[:3, :3] = R.T.to(A.device) / scale  # P' [s R p; 1] = P [p; 1]
    P = sample.lidar_to_image.to(torch.float64) @ A

    M = (R * scale).to(sample.points.dtype)
    points = sample.points.clone()
    points[:, :3] = sample.points[:, :3] @ M.T
    b = sample.boxes
    wrapped = torch.remainder(b.yaw + angle + math.pi, 2 * math.pi) - math.pi
    boxes = b.replace(center=b.center @ M.T.to(b.center.dtype), size=b.size * scale, yaw=wrapped.to(b.yaw.dtype))
    return sample.replace(points=points, lidar_to_image=P, boxes=boxes)


#: OpenCV's RGB -> grey weights (``cv2.COLOR_RGB2GRAY``).
GRAY_WEIGHTS = (0.299, 0.587, 0.114)


def jitter_image(image: Tensor, brightness: float, contrast: float, saturation: float, hue: float) -> Tensor:
    """Colour-jitter an RGB image, in this order: brightness, contrast, saturation, hue.

    Args:
        image (Tensor[H, W, 3], uint8): RGB.
        brightness: factor on every channel (1 = unchanged).
        contrast: factor on the distance to the mean grey level of the image (1 = unchanged).
        saturation: factor on the HSV saturation (1 = unchanged, 0 = grey).
        hue: shift of the HSV hue, in turns (0 = unchanged, 1/3 = red -> green).

    Returns:
        Tensor[H, W, 3], uint8 (values rounded and clipped to [0, 255]).

    Brightness and contrast map each channel value on its own, so they are one 256-entry look-up
    table (the mean grey of the brightened image comes from the channels' histograms); only
    saturation and hue go through OpenCV's float HSV, on contiguous planes. The values are those of
    the per-pixel float32 formulas (to the rounding of the mean); 2.5x faster on a KITTI-sized image.
    """
    src = np.ascontiguousarray(image.cpu().numpy())
    if src.size == 0:
        return image.clone()
    levels = np.arange(256, dtype=np.float32)
    bright = np.clip(levels * np.float32(brightness), 0.0, 255.0)  # [256]: each value after brightness
    counts = np.stack([np.bincount(src[..., c].ravel(), minlength=256) for c in range(3)])  # [3, 256]
    mean = float(np.dot(np.asarray(GRAY_WEIGHTS), counts @ bright.astype(np.float64))) / (src.shape[0] * src.shape[1])
    lut = np.clip((bright - np.float32(mean)) * np.float32(contrast) + np.float32(mean), 0.0, 255.0)  # [256] float32
    if saturation == 1.0 and hue == 0.0:
        out = cv2.LUT(src, np.clip(np.rint(lut), 0, 255).astype(np.uint8))
        return torch.from_numpy(out).to(image.device)
    x = cv2.LUT(src, lut / np.float32(255.0))  # float32 RGB in [0, 1]
    hsv = cv2.cvtColor(x, cv2.COLOR_RGB2HSV)  # H in [0, 360), S and V in [0, 1]
    h, s = hsv[..., 0], hsv[..., 1]  # views: every operation below is in place
    np.multiply(s, np.float32(saturation), out=s)
    np.clip(s, 0.0, 1.0, out=s)
    np.add(h, np.float32(math.fmod(hue, 1.0) * 360.0), out=h)  # |shift| < 360: one wrap at most, as np.mod's
    np.subtract(h, np.float32(360.0), out=h, where=h >= 360.0)
    np.add(h, np.float32(360.0), out=h, where=h < 0.0)
    rgb = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    np.multiply(rgb, np.float32(255.0), out=rgb)
    np.rint(rgb, out=rgb)
    np.clip(rgb, 0.0, 255.0, out=rgb)
    return torch.from_numpy(rgb.astype(np.uint8)).to(image.device)


# ----------------------------------------------------------------------------------------------
# Stages
# ----------------------------------------------------------------------------------------------


class LabelCrop:
    """Crop ``width`` x ``height`` pixels around a randomly chosen label (PAPER.md "Training").

    A label is chosen among the class boxes (not ``IGNORE``) whose image position
    (``label_positions``) lies in the image, with probability proportional to
    ``volume ** -volume_power`` (volume = l * w * h, m^3): small objects are chosen more often.
    The window is centred on that position, shifted by a uniform random offset of up to
    ``max_shift`` times the crop size on each axis (so the label is not centred but stays inside:
    ``max_shift <= 0.5``), then moved inside the image. Without such a label the window is placed
    uniformly at random. Where the image is smaller than the crop, the window starts at 0 on that
    axis and the patch is zero-padded on the right / bottom. See ``crop_sample`` for what happens
    to points, boxes and dontcare regions.

    Args:
        width, height: crop size (px).
        volume_power: exponent of the selection weight ``volume ** -volume_power`` (0 = uniform).
        max_shift: largest shift of the window, as a fraction of the crop size, in [0, 0.5].
        enabled: False makes the stage a no-op.
        min_depth: smallest camera depth (m) of a point or box centre that counts as visible.
    """

    def __init__(
        self,
        width: int = 256,
        height: int = 256,
        volume_power: float = 1.0,
        max_shift: float = 0.5,
        enabled: bool = True,
        min_depth: float = 0.1,
    ) -> None:
        if int(width) < 1 or int(height) < 1:
            raise ConfigError(f"augment option LabelCrop width/height must be >= 1 px, got {width} x {height}")
        if not 0.0 <= float(max_shift) <= 0.5:
            raise ConfigError(
                f"augment option LabelCrop max_shift must be in [0, 0.5] (label stays inside), got {max_shift}"
            )
        if not math.isfinite(float(volume_power)):
            raise ConfigError(f"augment option LabelCrop volume_power must be finite, got {volume_power}")
        self.width, self.height = int(width), int(height)
        self.volume_power = float(volume_power)
        self.max_shift = float(max_shift)
        self.enabled = bool(enabled)
        self.min_depth = float(min_depth)

    def selection_weights(self, sample: Sample) -> tuple[Tensor, Tensor]:
        """Candidate labels and their selection weights.

        Returns:
            uv (Tensor[N, 2]): image position of every box.
            weight (Tensor[N], float64): ``volume ** -volume_power`` for candidates, 0 for the
                rest (``IGNORE`` boxes, boxes without a position inside the image).
        """
        boxes = sample.boxes
        H, W = sample.image_hw
        uv, valid = label_positions(boxes, sample.lidar_to_image, self.min_depth)
        inside = valid & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        cand = inside & (boxes.label != IGNORE)
        volume = boxes.size.to(torch.float64).prod(dim=1).clamp(min=1e-6)
        weight = torch.where(cand, volume.pow(-self.volume_power), torch.zeros_like(volume))
        return uv, weight

    @staticmethod
    def _start(centre: float, shift: float, size: int, full: int) -> int:
        """Window start on one axis: centred on ``centre`` plus ``shift``, holding its pixel, inside ``full``."""
        if full <= size:
            return 0
        pixel = int(math.floor(centre))
        start = int(math.floor(centre - size / 2 + shift))
        start = min(max(start, pixel - size + 1), pixel)
        return min(max(start, 0), full - size)

    def choose_window(self, sample: Sample, generator: torch.Generator) -> tuple[int, int, int]:
        """Top-left pixel (u0, v0) of the crop window and the index of the chosen box (-1: random window)."""
        H, W = sample.image_hw
        w, h = self.width, self.height
        uv, weight = self.selection_weights(sample)
        if bool((weight > 0).any()):
            k = int(torch.multinomial(weight, 1, generator=generator))
            shift = (torch.rand(2, generator=generator, dtype=torch.float64) * 2 - 1) * self.max_shift
            cu, cv = float(uv[k, 0]), float(uv[k, 1])
            return self._start(cu, float(shift[0]) * w, w, W), self._start(cv, float(shift[1]) * h, h, H), k
        u0 = int(torch.randint(0, max(W - w, 0) + 1, (1,), generator=generator))
        v0 = int(torch.randint(0, max(H - h, 0) + 1, (1,), generator=generator))
        return u0, v0, -1

    def __call__(self, sample: Sample, generator: torch.Generator) -> Sample:
        if not self.enabled:
            return sample
        u0, v0, _ = self.choose_window(sample, generator)
        return crop_sample(sample, u0, v0, self.width, self.height, self.min_depth)

    def __repr__(self) -> str:
        return (
            f"LabelCrop(width={self.width}, height={self.height}, volume_power={self.volume_power}, "
            f"max_shift={self.max_shift}, enabled={self.enabled})"
        )


class HorizontalFlip:
    """Mirror the sample left-right with probability ``p`` (see ``flip_sample``)."""

    def __init__(self, p: float = 0.5, min_depth: float = 0.1) -> None:
        self.p = _check_prob("HorizontalFlip.p", p)
        self.min_depth = float(min_depth)

    def __call__(self, sample: Sample, generator: torch.Generator) -> Sample:
        if float(torch.rand((), generator=generator)) >= self.p:
            return sample
        return flip_sample(sample, self.min_depth)

    def __repr__(self) -> str:
        return f"HorizontalFlip(p={self.p})"


class GlobalRotation:
    """Rotate the LiDAR frame about z by an angle uniform in ``[-max_angle, max_angle]`` degrees, with
    probability ``p`` (see ``transform_sample``; OpenPCDet's ``random_world_rotation``: 22.5 degrees on
    nuScenes, 45 on KITTI). Objects rotated out of the BEV grid leave it as at its edge."""

    def __init__(self, max_angle: float = 22.5, p: float = 1.0) -> None:
        if not 0.0 <= float(max_angle) <= 180.0:
            raise ConfigError(f"augment option GlobalRotation.max_angle must be in [0, 180] degrees, got {max_angle}")
        self.max_angle = float(max_angle)
        self.p = _check_prob("GlobalRotation.p", p)

    def __call__(self, sample: Sample, generator: torch.Generator) -> Sample:
        r = torch.rand(2, generator=generator, dtype=torch.float64).tolist()
        if r[0] >= self.p or self.max_angle == 0.0:
            return sample
        return transform_sample(sample, math.radians(self.max_angle * (2 * r[1] - 1)))

    def __repr__(self) -> str:
        return f"GlobalRotation(max_angle={self.max_angle}, p={self.p})"


class GlobalScaling:
    """Scale the LiDAR frame about the sensor by a factor uniform in ``[low, high]``, with probability
    ``p`` (see ``transform_sample``; OpenPCDet's ``random_world_scaling``: [0.95, 1.05])."""

    def __init__(self, low: float = 0.95, high: float = 1.05, p: float = 1.0) -> None:
        if not 0.0 < float(low) <= float(high) or not math.isfinite(float(high)):
            raise ConfigError(f"augment option GlobalScaling needs 0 < low <= high, got low={low}, high={high}")
        self.low, self.high = float(low), float(high)
        self.p = _check_prob("GlobalScaling.p", p)

    def __call__(self, sample: Sample, generator: torch.Generator) -> Sample:
        r = torch.rand(2, generator=generator, dtype=torch.float64).tolist()
        if r[0] >= self.p or self.low == self.high == 1.0:
            return sample
        return transform_sample(sample, 0.0, self.low + (self.high - self.low) * r[1])

    def __repr__(self) -> str:
        return f"GlobalScaling(low={self.low}, high={self.high}, p={self.p})"


def _factor(spread: float, u: float) -> float:
    """A factor uniform in ``[1 - spread, 1 + spread]`` (clamped at 0) from ``u`` uniform in [0, 1)."""
    return max(0.0, 1.0 + spread * (2.0 * u - 1.0))


class ColorJitter:
    """Random colour jitter of the image with probability ``p``; geometry is untouched.

    Factors are drawn uniformly: brightness, contrast and saturation in ``[1 - x, 1 + x]``
    (clamped at 0), hue shift in ``[-hue, hue]`` turns; applied by ``jitter_image`` in that order.
    """

    def __init__(
        self, brightness: float = 0.2, contrast: float = 0.2, saturation: float = 0.2, hue: float = 0.02, p: float = 1.0
    ) -> None:
        for name, v in (("brightness", brightness), ("contrast", contrast), ("saturation", saturation)):
            if not float(v) >= 0.0:
                raise ConfigError(f"augment option ColorJitter.{name} must be >= 0, got {v}")
        if not 0.0 <= float(hue) <= 0.5:
            raise ConfigError(f"augment option ColorJitter.hue must be in [0, 0.5] turns, got {hue}")
        self.brightness, self.contrast, self.saturation, self.hue = map(float, (brightness, contrast, saturation, hue))
        self.p = _check_prob("ColorJitter.p", p)

    def __call__(self, sample: Sample, generator: torch.Generator) -> Sample:
        r = torch.rand(5, generator=generator, dtype=torch.float64).tolist()
        if r[0] >= self.p:
            return sample
        image = jitter_image(
            sample.image,
            _factor(self.brightness, r[1]),
            _factor(self.contrast, r[2]),
            _factor(self.saturation, r[3]),
            self.hue * (2 * r[4] - 1),
        )
        return sample.replace(image=image)

    def __repr__(self) -> str:
        return (
            f"ColorJitter(brightness={self.brightness}, contrast={self.contrast}, saturation={self.saturation}, "
            f"hue={self.hue}, p={self.p})"
        )


class Augment:
    """Apply ``stages`` in order with one generator (an empty list is the identity)."""

    def __init__(self, stages: Sequence[Stage] = ()) -> None:
        self.stages = list(stages) if stages is not None else []
        for i, s in enumerate(self.stages):
            if not callable(s):
                raise ConfigError(f"augment option stages[{i}] is not a stage (a callable), got {s!r}")

    def __call__(self, sample: Sample, generator: torch.Generator) -> Sample:
        for stage in self.stages:
            sample = stage(sample, generator)
        return sample

    def __repr__(self) -> str:
        return f"Augment({self.stages!r})"

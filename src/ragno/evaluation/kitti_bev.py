"""KITTI's bird's-eye-view and 3D average precision on rotated boxes, as the official devkit computes them.

This reproduces the BEV and 3D metrics of the official KITTI object devkit in the Python form most
papers report (``kitti_object_eval_python`` in OpenPCDet / second.pytorch), vectorised in torch over
frames. AP is returned as a fraction in [0, 1] (the devkit prints 100 times it).

Boxes
-----
``rotated_bev_iou`` takes boxes ``(cx, cy, length, width, yaw)`` in a plane, yaw counter-clockwise
from the x axis, and computes in float64: the intersection is the convex polygon whose vertices are
the entry and exit points of each box's edges clipped to the other box (this contains every corner
of one box inside the other and every edge crossing); they are sorted by angle around their
centroid and the shoelace formula gives the area. A zero-size box has IoU 0 with everything.

A KITTI object's BEV box is centred on its camera ``(x, z)`` with length ``l`` and width ``w``; the
devkit's ``rotate_iou`` turns the rectangle *clockwise* by ``rotation_y`` in the (x, z) plane
(heading ``(cos ry, -sin ry)``, the physical footprint), i.e. ``yaw = -rotation_y`` here. The sign
matters: mirroring every footprint about its own centre changes the IoU of offset boxes.

The 3D IoU (``iou_3d``, boxes ``(cx, cy, cz, length, width, height, yaw)``, cz the centre of the
vertical extent) is the footprints' overlap area times the overlap of the vertical extents, over the
union of the two volumes; a KITTI object spans ``[y - h, y]`` on the camera's downward y axis (its
location is the bottom face's centre), as in the devkit's ``d3_box_overlap``.

Per frame, class and difficulty (the devkit's ``clean_data``)
-------------------------------------------------------------
Difficulties easy / moderate / hard have MIN_HEIGHT 40 / 25 / 25 px (2D box height ``y2 - y1``),
MAX_OCCLUSION 0 / 1 / 2 and MAX_TRUNCATION 0.15 / 0.3 / 0.5. Names compare case-insensitively.

* A ground truth is *valid* (counted, can be a true positive) when it is of the class and not
  ignored (occluded <= MAX_OCCLUSION, truncated <= MAX_TRUNCATION, height > MIN_HEIGHT). It is
  *ignored* (it absorbs one detection, which is then neither TP nor FP) when it is of the
  neighbouring class (Van for Car, Person_sitting for Pedestrian) or of the class but too hard.
  Any other ground truth (other classes, DontCare) plays no role: DontCare regions only matter to
  the devkit's 2D-box metric.
* A detection is *ignored* when its 2D height ``|y2 - y1|`` is below MIN_HEIGHT (whatever its
  class: the devkit's rule), else *of the class* when its name is the class, else it plays no role.

Matching (the devkit's ``compute_statistics``)
----------------------------------------------
Ground truths are taken in their order in the frame; each looks at the detections (in their order)
that are not yet assigned, play a role, and (second pass) score >= the threshold, with overlap
strictly greater than ``min_overlap``:

* first pass (thresholds 0): the highest-scoring one (the first on ties) is taken;
* second pass (at a score threshold): the detection of the class with the highest overlap (the
  first on ties), else the first ignored detection.

A taken detection is assigned; it is a true positive when the ground truth is valid and the
detection not ignored. An unassigned, not ignored detection of the class scoring >= the threshold
is a false positive.

Precision and AP (``get_thresholds``, ``eval_class``, ``get_mAP``)
------------------------------------------------------------------
The first pass's true-positive scores over all frames, sorted descending, give up to 41 score
thresholds: walking down them with a current recall point c (0, then 1/40 more per threshold taken),
the i-th score (recall l = (i+1)/N, the next one's r = (i+2)/N, N valid ground truths) is skipped
when r - c < c - l, unless it is the last. At each threshold the second pass counts TP and FP over
all frames; precision = TP / (TP + FP), made non-increasing (the max over it and every later
threshold) and padded with zeros to 41 points. AP R40 = mean of points 1..40, AP R11 = mean of
points 0, 4, ..., 40. A class without valid ground truth at a difficulty has AP NaN. As in the
devkit, a class needs at least 41 valid ground truths before perfect detections reach AP 1 (40
perfect ones give R40 39/40), and a threshold at which every detection went to ignored ground truth
(TP = FP = 0: only where detections overlap several ground truths) has precision 0/0 = NaN, which the
envelope carries to the earlier points and so into the AP.

Vectorisation
-------------
IoUs are computed once, for the (detection, ground truth) pairs of each frame. For each class and
difficulty, the frames with a detection that plays a role are packed as rows of [rows, slots]
tables (each frame's objects in their order, those playing no role left out, rows sorted by their
number of ground truths), and the sequential loop over ground truths becomes a loop over the ground
truth slot, every frame (and, in the second pass, every threshold) at once; ties go to the first
detection as in the devkit's strict ``>`` (``argmax`` returns the first maximum).

Differences from the devkit: the IoU is computed in float64 (the devkit's in float32 on the GPU)
and "no detection yet" compares as -inf (the devkit's sentinel is -1e7); detection scores must be
finite.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Iterable, Mapping, Sequence

import torch
from torch import Tensor

DIFFICULTIES: tuple[str, ...] = ("easy", "moderate", "hard")
MIN_HEIGHT: tuple[float, ...] = (40.0, 25.0, 25.0)
MAX_OCCLUSION: tuple[int, ...] = (0, 1, 2)
MAX_TRUNCATION: tuple[float, ...] = (0.15, 0.3, 0.5)
#: class (lower case) -> the neighbouring type whose boxes are ignored rather than missed.
NEIGHBOUR_CLASSES: Mapping[str, str] = {"car": "van", "pedestrian": "person_sitting"}
#: the official moderate BEV thresholds.
DEFAULT_MIN_OVERLAP: Mapping[str, float] = {"Car": 0.7, "Pedestrian": 0.5, "Cyclist": 0.5}
N_SAMPLE_PTS = 41
INTERPOLATIONS: tuple[str, ...] = ("R40", "R11")
METRICS: tuple[str, ...] = ("bev", "3d")
_F64 = torch.float64
_PAIR_CHUNK = 1 << 18  # pairs per IoU batch (about 100 MB of temporaries)


# ----------------------------------------------------------------------------------------------
# Rotated BEV IoU
# ----------------------------------------------------------------------------------------------


def _corners(cx: Tensor, cy: Tensor, half_l: Tensor, half_w: Tensor, cos: Tensor, sin: Tensor) -> tuple[Tensor, Tensor]:
    """Counter-clockwise corners, x and y Tensors[P, 4]."""
    sx = torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=_F64, device=cx.device)
    sy = torch.tensor([1.0, 1.0, -1.0, -1.0], dtype=_F64, device=cx.device)
    lx, ly = half_l[:, None] * sx, half_w[:, None] * sy
    return cx[:, None] + cos[:, None] * lx - sin[:, None] * ly, cy[:, None] + sin[:, None] * lx + cos[:, None] * ly


def _slab(x0: Tensor, dx: Tensor, h: Tensor) -> tuple[Tensor, Tensor]:
    """Parameter range of ``x0 + t dx`` inside ``[-h, h]`` (empty: lo > hi)."""
    moving = dx.abs() > 1e-300
    inv = 1.0 / torch.where(moving, dx, 1.0)
    ta, tb = (-h - x0) * inv, (h - x0) * inv
    inside = x0.abs() <= h
    lo = torch.where(moving, torch.minimum(ta, tb), torch.where(inside, -math.inf, math.inf))
    hi = torch.where(moving, torch.maximum(ta, tb), torch.where(inside, math.inf, -math.inf))
    return lo, hi


def _clip_edges(
    xs: Tensor, ys: Tensor, cx: Tensor, cy: Tensor, ux: Tensor, uy: Tensor, hl: Tensor, hw: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """Clip each edge of the polygon ``xs, ys`` (Tensors[P, 4]) to the box of centre (cx, cy), length
    axis (ux, uy) and half sizes hl, hw.

    Returns the entry and exit point of each edge, x and y Tensors[P, 8], and which exist, Bool[P, 8].
    """
    ex, ey = xs.roll(-1, dims=1) - xs, ys.roll(-1, dims=1) - ys
    rx, ry = xs - cx[:, None], ys - cy[:, None]
    ux, uy = ux[:, None], uy[:, None]
    lo_x, hi_x = _slab(rx * ux + ry * uy, ex * ux + ey * uy, hl[:, None])
    lo_y, hi_y = _slab(ry * ux - rx * uy, ey * ux - ex * uy, hw[:, None])
    t0 = torch.maximum(lo_x, lo_y).clamp(min=0.0)
    t1 = torch.minimum(hi_x, hi_y).clamp(max=1.0)
    ok = t0 <= t1
    t = torch.stack([torch.where(ok, t0, 0.0), torch.where(ok, t1, 0.0)], dim=2)  # [P, 4, 2]
    px = (xs[..., None] + t * ex[..., None]).flatten(1)
    py = (ys[..., None] + t * ey[..., None]).flatten(1)
    return px, py, ok.repeat_interleave(2, dim=1)


def _convex_area(px: Tensor, py: Tensor, ok: Tensor) -> Tensor:
    """Area of the convex hull of the valid points (all on its boundary), Tensor[P]."""
    n = ok.sum(1)
    w = ok.to(_F64)
    denom = n.clamp(min=1).to(_F64)
    rx = px - ((px * w).sum(1) / denom)[:, None]
    ry = py - ((py * w).sum(1) / denom)[:, None]
    angle = torch.where(ok, torch.atan2(ry, rx), 10.0)
    order = angle.argsort(dim=1)
    rx, ry, valid = rx.gather(1, order), ry.gather(1, order), ok.gather(1, order)
    rx, ry = torch.where(valid, rx, rx[:, :1]), torch.where(valid, ry, ry[:, :1])  # padding repeats the first point
    cross = rx * ry.roll(-1, dims=1) - ry * rx.roll(-1, dims=1)
    return torch.where(n >= 3, 0.5 * cross.sum(1), 0.0)


def _paired_inter_dense(a: Tensor, b: Tensor) -> Tensor:
    """Intersection area of row i of ``a`` with row i of ``b`` (Tensors[P, 5] float64)."""
    # Work in a frame centred on a's centre (keeps coordinates small).
    bx, by = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
    ax, ay = torch.zeros_like(bx), torch.zeros_like(by)
    la, wa, lb, wb = (t.clamp(min=0.0) for t in (a[:, 2], a[:, 3], b[:, 2], b[:, 3]))
    cos_a, sin_a, cos_b, sin_b = a[:, 4].cos(), a[:, 4].sin(), b[:, 4].cos(), b[:, 4].sin()
    # Clip against boxes enlarged by 1e-13 of the scale (about 500 ulps), so that rounding never
    # loses a vertex on a shared boundary; the area this adds is about 1e-13 of the boxes'.
    tol = 1e-13 * torch.stack([la, wa, lb, wb, bx.abs(), by.abs()], 1).amax(1)
    xa, ya = _corners(ax, ay, la / 2, wa / 2, cos_a, sin_a)
    xb, yb = _corners(bx, by, lb / 2, wb / 2, cos_b, sin_b)
    pxa, pya, oka = _clip_edges(xa, ya, bx, by, cos_b, sin_b, lb / 2 + tol, wb / 2 + tol)
    pxb, pyb, okb = _clip_edges(xb, yb, ax, ay, cos_a, sin_a, la / 2 + tol, wa / 2 + tol)
    inter = _convex_area(torch.cat([pxa, pxb], 1), torch.cat([pya, pyb], 1), torch.cat([oka, okb], 1))
    return torch.minimum(inter.clamp(min=0.0), torch.minimum(la * wa, lb * wb))


def _check_paired(a: Tensor, b: Tensor, width: int) -> None:
    if a.shape != b.shape or a.dim() != 2 or a.shape[1] != width:
        raise ValueError(f"expected two Tensor[P, {width}] of the same shape, got {tuple(a.shape)} and {tuple(b.shape)}")


def paired_rotated_bev_intersection(a: Tensor, b: Tensor) -> Tensor:
    """Overlap area of row i of ``a`` with row i of ``b``.

    Args:
        a, b (Tensor[P, 5]): boxes (cx, cy, length, width, yaw), yaw counter-clockwise (rad);
            negative sizes count as 0.

    Returns:
        Tensor[P] float64, at most the smaller box's area.
    """
    _check_paired(a, b, 5)
    a, b = a.to(_F64), b.to(_F64)
    out = torch.zeros(a.shape[0], dtype=_F64, device=a.device)
    # Only pairs whose circumscribed circles meet can overlap.
    ra = 0.5 * torch.hypot(a[:, 2], a[:, 3])
    rb = 0.5 * torch.hypot(b[:, 2], b[:, 3])
    near = (torch.hypot(*(a[:, :2] - b[:, :2]).unbind(1)) <= (ra + rb) * (1 + 1e-9)).nonzero().squeeze(1)
    for s in range(0, near.numel(), _PAIR_CHUNK):
        idx = near[s : s + _PAIR_CHUNK]
        out[idx] = _paired_inter_dense(a[idx], b[idx])
    return out


def _ratio(inter: Tensor, size_a: Tensor, size_b: Tensor) -> Tensor:
    union = size_a + size_b - inter
    return torch.where(union > 0, inter / torch.where(union > 0, union, 1.0), 0.0)


def paired_rotated_bev_iou(a: Tensor, b: Tensor) -> Tensor:
    """IoU of row i of ``a`` with row i of ``b``.

    Args:
        a, b (Tensor[P, 5]): boxes (cx, cy, length, width, yaw), yaw counter-clockwise (rad);
            negative sizes count as 0.

    Returns:
        Tensor[P] float64 in [0, 1]: 0 for a zero-size box, 1 for identical boxes.
    """
    inter = paired_rotated_bev_intersection(a, b)
    a, b = a.to(_F64), b.to(_F64)
    return _ratio(inter, a[:, 2].clamp(min=0) * a[:, 3].clamp(min=0), b[:, 2].clamp(min=0) * b[:, 3].clamp(min=0))


#: columns of a 3D box (cx, cy, cz, length, width, height, yaw) that make its BEV footprint.
BEV_OF_3D: tuple[int, ...] = (0, 1, 3, 4, 6)


def paired_iou_3d(a: Tensor, b: Tensor) -> Tensor:
    """3D IoU of row i of ``a`` with row i of ``b``: the rotated footprints' overlap area times the
    overlap of the vertical extents, over the union of the volumes (KITTI's ``d3_box_overlap``).

    Args:
        a, b (Tensor[P, 7]): boxes (cx, cy, cz, length, width, height, yaw) with cz the *centre* of
            the vertical extent and yaw counter-clockwise about the vertical axis (rad); negative
            sizes count as 0.

    Returns:
        Tensor[P] float64 in [0, 1].
    """
    _check_paired(a, b, 7)
    a, b = a.to(_F64), b.to(_F64)
    cols = list(BEV_OF_3D)
    area = paired_rotated_bev_intersection(a[:, cols], b[:, cols])
    ha, hb = a[:, 5].clamp(min=0), b[:, 5].clamp(min=0)
    top = torch.minimum(a[:, 2] + ha / 2, b[:, 2] + hb / 2)
    bottom = torch.maximum(a[:, 2] - ha / 2, b[:, 2] - hb / 2)
    inter = area * (top - bottom).clamp(min=0.0)

    def volume(x: Tensor) -> Tensor:
        return x[:, 3].clamp(min=0) * x[:, 4].clamp(min=0) * x[:, 5].clamp(min=0)

    return _ratio(inter, volume(a), volume(b))


def _all_pairs(paired: Any, a: Tensor, b: Tensor, width: int) -> Tensor:
    if a.dim() != 2 or b.dim() != 2 or a.shape[1] != width or b.shape[1] != width:
        raise ValueError(f"expected Tensor[N, {width}] and Tensor[M, {width}], got {tuple(a.shape)} and {tuple(b.shape)}")
    n, m = a.shape[0], b.shape[0]
    out = torch.zeros(n, m, dtype=_F64, device=a.device)
    rows = max(1, _PAIR_CHUNK // max(m, 1))
    for s in range(0, n, rows):  # chunks of rows, at most _PAIR_CHUNK pairs each
        k = min(rows, n - s)
        out[s : s + k] = paired(a[s : s + k].repeat_interleave(m, dim=0), b.repeat(k, 1)).reshape(k, m)
    return out


def rotated_bev_iou(a: Tensor, b: Tensor) -> Tensor:
    """IoU of every box of ``a`` (Tensor[N, 5]) with every box of ``b`` (Tensor[M, 5]), Tensor[N, M]
    float64; boxes as in ``paired_rotated_bev_iou``."""
    return _all_pairs(paired_rotated_bev_iou, a, b, 5)


def iou_3d(a: Tensor, b: Tensor) -> Tensor:
    """3D IoU of every box of ``a`` (Tensor[N, 7]) with every box of ``b`` (Tensor[M, 7]), Tensor[N, M]
    float64; boxes as in ``paired_iou_3d``."""
    return _all_pairs(paired_iou_3d, a, b, 7)


# ----------------------------------------------------------------------------------------------
# Frames
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class KittiFrameObjects:
    """The objects of one frame (ground truth or detections), one row each.

    Attributes:
        names: KITTI types ("Car", "Van", "Pedestrian", "DontCare", ...).
        truncated (Tensor[N] float), occluded (Tensor[N] long): as in a label line.
        bbox (Tensor[N, 4]): 2D image box (x1, y1, x2, y2) in pixels.
        dims_hwl (Tensor[N, 3]): height, width, length (m).
        location (Tensor[N, 3]): bottom-face centre in the rectified camera frame (m).
        rotation_y (Tensor[N]): heading around the camera's y axis (rad).
        score (Tensor[N]): detection confidence (zeros for ground truth).
    """

    names: tuple[str, ...]
    truncated: Tensor
    occluded: Tensor
    bbox: Tensor
    dims_hwl: Tensor
    location: Tensor
    rotation_y: Tensor
    score: Tensor

    def __post_init__(self) -> None:
        n = len(self.names)
        shapes = {"truncated": (n,), "occluded": (n,), "bbox": (n, 4), "dims_hwl": (n, 3), "location": (n, 3),
                  "rotation_y": (n,), "score": (n,)}  # fmt: skip
        for field, shape in shapes.items():
            got = tuple(getattr(self, field).shape)
            if got != shape:
                raise ValueError(f"KittiFrameObjects.{field} has shape {got}, expected {shape} ({n} names)")

    def __len__(self) -> int:
        return len(self.names)

    @classmethod
    def from_objects(cls, objs: Iterable[Any]) -> KittiFrameObjects:
        """From objects with ``type, truncated, occluded, bbox, h, w, l, location, rotation_y, score``
        (``ragno.data.kitti.KittiObject``); a score of None becomes 0."""
        objs = list(objs)
        if not objs:
            return cls.empty()

        def f64(values: list) -> Tensor:
            return torch.tensor(values, dtype=_F64)

        return cls(
            names=tuple(str(o.type) for o in objs),
            truncated=f64([float(o.truncated) for o in objs]),
            occluded=torch.tensor([int(o.occluded) for o in objs], dtype=torch.long),
            bbox=f64([[float(v) for v in o.bbox] for o in objs]),
            dims_hwl=f64([[float(o.h), float(o.w), float(o.l)] for o in objs]),
            location=f64([[float(v) for v in o.location] for o in objs]),
            rotation_y=f64([float(o.rotation_y) for o in objs]),
            score=f64([0.0 if o.score is None else float(o.score) for o in objs]),
        )

    @classmethod
    def empty(cls) -> KittiFrameObjects:
        """A frame without objects."""
        z = torch.zeros(0, dtype=_F64)
        return cls((), z, torch.zeros(0, dtype=torch.long), z.reshape(0, 4), z.reshape(0, 3), z.reshape(0, 3), z, z)

    def boxes_3d(self) -> Tensor:
        """Tensor[N, 7] float64: (x, z, y - h / 2, l, w, h, -rotation_y) for ``iou_3d``: the footprint
        as in ``bev_boxes`` and the vertical extent ``[y - h, y]`` of the camera's (downward) y axis,
        as the devkit's ``d3_box_overlap``."""
        loc, dims = self.location.to(_F64), self.dims_hwl.to(_F64)
        h = dims[:, 0]
        return torch.stack([loc[:, 0], loc[:, 2], loc[:, 1] - h / 2, dims[:, 2], dims[:, 1], h, -self.rotation_y.to(_F64)], dim=1)

    def bev_boxes(self) -> Tensor:
        """Tensor[N, 5] float64: (x, z, l, w, -rotation_y), the devkit's footprints for ``rotated_bev_iou``."""
        return self.boxes_3d()[:, list(BEV_OF_3D)]


@dataclass(frozen=True)
class _Flat:
    """Every frame's objects in one table, frame after frame (each frame's rows in their order)."""

    frame: Tensor  # [N] long
    names: list[str]  # lower case
    truncated: Tensor
    occluded: Tensor
    height: Tensor  # bbox y2 - y1
    boxes: Tensor  # [N, 7] (``KittiFrameObjects.boxes_3d``)
    score: Tensor
    vocab: dict[str, int]  # name -> code
    code: Tensor  # [N] long

    @staticmethod
    def of(frames: Sequence[KittiFrameObjects]) -> _Flat:
        counts = torch.tensor([len(f) for f in frames], dtype=torch.long)

        def cat(field: str, shape: tuple[int, ...], dtype: torch.dtype = _F64) -> Tensor:
            if not frames:
                return torch.zeros(0, *shape, dtype=dtype)
            return torch.cat([getattr(f, field).reshape(-1, *shape).to("cpu", dtype) for f in frames])

        bbox = cat("bbox", (4,))
        names = [n.lower() for f in frames for n in f.names]
        vocab = {n: i for i, n in enumerate(dict.fromkeys(names))}
        boxes = torch.cat([f.boxes_3d().cpu() for f in frames]) if frames else torch.zeros(0, 7, dtype=_F64)
        return _Flat(
            frame=torch.repeat_interleave(torch.arange(len(frames)), counts),
            names=names,
            truncated=cat("truncated", ()),
            occluded=cat("occluded", (), torch.long),
            height=bbox[:, 3] - bbox[:, 1],
            boxes=boxes,
            score=cat("score", ()),
            vocab=vocab,
            code=torch.tensor([vocab[n] for n in names], dtype=torch.long),
        )

    def is_name(self, name: str | None) -> Tensor:
        """Bool Tensor[N]: the (lower-case) name is ``name`` (None: no row)."""
        if name is None or name not in self.vocab:
            return torch.zeros(len(self.names), dtype=torch.bool)
        return self.code == self.vocab[name]


# ----------------------------------------------------------------------------------------------
# Result
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class KittiBEVResult:
    """KITTI BEV AP per class and difficulty.

    Attributes:
        classes: class names, rows of the tensors.
        min_overlap: the IoU each class's match had to exceed.
        ap_r40, ap_r11 (Tensor[C, 3] float64): AP in [0, 1] per class and difficulty (columns
            ``DIFFICULTIES``), NaN where the class has no valid ground truth (or, as in the devkit,
            where a threshold's precision is 0/0: module docstring).
        num_gt (Tensor[C, 3] long): valid ground truths.
        metric: ``"bev"`` or ``"3d"``, the overlap the matches were made on.
    """

    classes: tuple[str, ...]
    min_overlap: tuple[float, ...]
    ap_r40: Tensor
    ap_r11: Tensor
    num_gt: Tensor
    metric: str = "bev"

    def _table(self, interpolation: str) -> Tensor:
        if interpolation not in INTERPOLATIONS:
            raise ValueError(f"interpolation must be one of {INTERPOLATIONS}, got {interpolation!r}")
        return self.ap_r40 if interpolation == "R40" else self.ap_r11

    @staticmethod
    def _column(difficulty: str) -> int:
        if difficulty not in DIFFICULTIES:
            raise ValueError(f"difficulty must be one of {DIFFICULTIES}, got {difficulty!r}")
        return DIFFICULTIES.index(difficulty)

    def ap(self, cls: str, difficulty: str = "moderate", interpolation: str = "R40") -> float:
        """One AP as a float (NaN without ground truth)."""
        return float(self._table(interpolation)[self.classes.index(cls), self._column(difficulty)])

    def mean(self, difficulty: str = "moderate", interpolation: str = "R40") -> float:
        """Mean AP over the classes with valid ground truth at ``difficulty`` (NaN if none has, or if
        one of their APs is NaN)."""
        col = self._column(difficulty)
        has = self.num_gt[:, col] > 0
        return float(self._table(interpolation)[has, col].mean()) if bool(has.any()) else math.nan

    def to_dict(self) -> dict[str, dict[str, dict[str, float | int]]]:
        """``{class: {difficulty: {"R40": float, "R11": float, "num_gt": int}}}``."""
        return {
            c: {
                d: {"R40": float(self.ap_r40[i, j]), "R11": float(self.ap_r11[i, j]), "num_gt": int(self.num_gt[i, j])}
                for j, d in enumerate(DIFFICULTIES)
            }
            for i, c in enumerate(self.classes)
        }


# ----------------------------------------------------------------------------------------------
# The devkit's algorithm, all frames at once
# ----------------------------------------------------------------------------------------------


def get_thresholds(scores: Tensor, num_gt: int) -> Tensor:
    """The devkit's score thresholds (``get_thresholds``) from the true-positive scores, Tensor[T<=41]."""
    s = scores.to(_F64).sort(descending=True).values
    n = s.numel()
    if n == 0:
        return s
    i = torch.arange(n, dtype=_F64)
    l_recall = (i + 1) / num_gt
    r_recall = torch.where(i < n - 1, (i + 2) / num_gt, l_recall)
    not_last = i < n - 1
    picked, pos, current = [], 0, 0.0
    while pos < n:  # one turn per threshold (<= 41)
        skip = ((r_recall[pos:] - current) < (current - l_recall[pos:])) & not_last[pos:]
        pos += int((~skip).to(torch.uint8).argmax())  # the last one is never skipped
        picked.append(pos)
        current += 1 / (N_SAMPLE_PTS - 1.0)
        pos += 1
    return s[torch.tensor(picked[:N_SAMPLE_PTS], dtype=torch.long)]


def _first_pass(iou: Tensor, score: Tensor, ig_det: Tensor, ig_gt: Tensor, min_overlap: float, rows_with: list[int]) -> Tensor:
    """compute_statistics(compute_fp=False, thresh=0) on every row: the true-positive scores.

    ``iou`` is Tensor[G, R, D] (ground-truth slot, row, detection slot); ``rows_with[j]`` rows have a
    j-th ground truth (rows sorted by their number of ground truths).
    """
    free = ig_det != -1  # plays a role and not yet assigned
    found = []
    for j, n in enumerate(rows_with):  # ground-truth slots, every frame at once
        key = torch.where(free[:n] & (iou[j, :n] > min_overlap), score[:n], -math.inf)
        idx = key.argmax(1, keepdim=True)  # the highest score; the first of equal ones, as ">" does
        best = key.gather(1, idx)[:, 0]
        matched = best > -math.inf
        tp = matched & (ig_gt[:n, j] == 0) & (ig_det[:n].gather(1, idx)[:, 0] == 0)
        found.append(best[tp])
        free[:n].scatter_(1, idx, free[:n].gather(1, idx) & ~matched[:, None])
    return torch.cat(found) if found else torch.zeros(0, dtype=_F64)


def _second_pass(
    iou: Tensor, score: Tensor, ig_det: Tensor, ig_gt: Tensor, min_overlap: float, rows_with: list[int], thresholds: Tensor
) -> tuple[Tensor, Tensor]:
    """compute_statistics(compute_fp=True) at every threshold on every row: (tp, fp), Tensors[T]."""
    # One key per candidate: a detection of the class ranks by its overlap (> min_overlap >= 0), an
    # ignored one below any of those (-0.5, so the first of them wins), no candidate -1.
    key_of = torch.where((ig_det == 0)[None], iou, -0.5)  # [G, R, D]
    over = iou > min_overlap
    # free: plays a role, scores >= the threshold (not ignored_threshold) and is not yet assigned
    free = (ig_det != -1)[None] & (score[None] >= thresholds[:, None, None])  # [T, R, D]
    tp = torch.zeros(thresholds.numel(), dtype=torch.long)
    for j, n in enumerate(rows_with):
        key = torch.where(free[:, :n] & over[j, :n], key_of[j, :n], -1.0)
        idx = key.argmax(-1, keepdim=True)  # the highest overlap, the first of ties
        best = key.gather(-1, idx)[..., 0]
        tp += ((best >= 0) & (ig_gt[:n, j] == 0)).sum(1)
        free[:, :n].scatter_(-1, idx, free[:, :n].gather(-1, idx) & (best < -0.75)[..., None])
    fp = ((ig_det == 0)[None] & free).sum((1, 2))
    return tp, fp


def _compact(frame: Tensor, keep: Tensor, row_of_frame: Tensor, num_rows: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Row and slot of each kept item (items ordered by frame; each row keeps their order).

    Returns idx (kept items), row, slot, and the count of each row.
    """
    idx = keep.nonzero().squeeze(1)
    row = row_of_frame[frame[idx]]
    order = torch.sort(row, stable=True).indices
    idx, row = idx[order], row[order]
    counts = torch.bincount(row, minlength=num_rows)
    slot = torch.arange(idx.numel()) - (counts.cumsum(0) - counts)[row]
    return idx, row, slot, counts


def _class_ap(
    g: _Flat, d: _Flat, pairs: tuple[Tensor, Tensor, Tensor], ig_gt: Tensor, ig_det: Tensor, num_frames: int, min_overlap: float
) -> tuple[float, float]:
    """AP (R40, R11) of one class at one difficulty, given the ignore codes (-1, 0, 1) of every object."""
    num_valid = int((ig_gt == 0).sum())
    if num_valid == 0:
        return math.nan, math.nan
    rel_d = ig_det != -1
    if not bool(rel_d.any()):
        return 0.0, 0.0
    # Only frames with a detection that plays a role can produce a TP or FP; pack them as rows,
    # sorted by their number of ground truths that play a role (decreasing).
    has_det = torch.zeros(num_frames, dtype=torch.bool)
    has_det[d.frame[rel_d]] = True
    rel_g = (ig_gt != -1) & has_det[g.frame]
    frames = has_det.nonzero().squeeze(1)
    g_per_frame = torch.bincount(g.frame[rel_g], minlength=num_frames)[frames]
    frames = frames[torch.sort(g_per_frame, descending=True, stable=True).indices]
    R = frames.numel()
    row_of_frame = torch.full((num_frames,), -1, dtype=torch.long)
    row_of_frame[frames] = torch.arange(R)
    d_idx, d_row, d_slot, d_cnt = _compact(d.frame, rel_d, row_of_frame, R)
    g_idx, g_row, g_slot, g_cnt = _compact(g.frame, rel_g, row_of_frame, R)
    D, G = int(d_cnt.max()), int(g_cnt.max()) if g_cnt.numel() else 0

    score = torch.zeros(R, D, dtype=_F64)
    score[d_row, d_slot] = d.score[d_idx]
    igd = torch.full((R, D), -1, dtype=torch.long)
    igd[d_row, d_slot] = ig_det[d_idx]
    igg = torch.full((R, G), -1, dtype=torch.long)
    igg[g_row, g_slot] = ig_gt[g_idx]
    iou = torch.zeros(G, R, D, dtype=_F64)
    d_pos = torch.full((rel_d.numel(),), -1, dtype=torch.long)
    d_pos[d_idx] = torch.arange(d_idx.numel())
    g_pos = torch.full((rel_g.numel(),), -1, dtype=torch.long)
    g_pos[g_idx] = torch.arange(g_idx.numel())
    pd, pg, piou = pairs
    dp, gp = d_pos[pd], g_pos[pg]
    sel = (dp >= 0) & (gp >= 0)
    dp, gp = dp[sel], gp[sel]
    iou[g_slot[gp], d_row[dp], d_slot[dp]] = piou[sel]
    rows_with = (g_cnt[None, :] > torch.arange(G)[:, None]).sum(1).tolist()  # rows with a j-th gt

    thresholds = get_thresholds(_first_pass(iou, score, igd, igg, min_overlap, rows_with), num_valid)
    precision = torch.zeros(N_SAMPLE_PTS, dtype=_F64)
    if thresholds.numel():
        tp, fp = _second_pass(iou, score, igd, igg, min_overlap, rows_with, thresholds)
        prec = tp.to(_F64) / (tp + fp).to(_F64)
        precision[: prec.numel()] = prec.flip(0).cummax(0).values.flip(0)  # the envelope
    r40 = float(precision[1:].sum()) / 40
    r11 = float(precision[0::4].sum()) / 11
    return r40, r11


def _resolve_min_overlap(classes: Sequence[str], min_overlap: float | Mapping[str, float] | None) -> tuple[float, ...]:
    if min_overlap is None:
        min_overlap = DEFAULT_MIN_OVERLAP
    if isinstance(min_overlap, Mapping):
        missing = [c for c in classes if c not in min_overlap]
        if missing:
            raise ValueError(f"min_overlap has no value for {missing}")
        values = tuple(float(min_overlap[c]) for c in classes)
    else:
        values = (float(min_overlap),) * len(classes)
    if not all(0.0 <= v <= 1.0 for v in values):
        raise ValueError(f"min_overlap must lie in [0, 1], got {values}")
    return values


def _frame_pairs(
    g: _Flat, d: _Flat, g_keep: Tensor, d_keep: Tensor, num_frames: int, metric: str
) -> tuple[Tensor, Tensor, Tensor]:
    """Every (detection, ground truth) pair of the same frame among the kept ones, with IoU > 0."""
    gi_all = g_keep.nonzero().squeeze(1)
    di_all = d_keep.nonzero().squeeze(1)
    g_counts = torch.bincount(g.frame[gi_all], minlength=num_frames)
    g_start = g_counts.cumsum(0) - g_counts  # kept gts are ordered by frame
    per_det = g_counts[d.frame[di_all]]
    di = di_all.repeat_interleave(per_det)
    within = torch.arange(di.numel()) - (per_det.cumsum(0) - per_det).repeat_interleave(per_det)
    gi = gi_all[g_start[d.frame[di]] + within]
    if metric == "3d":
        iou = paired_iou_3d(d.boxes[di], g.boxes[gi])
    else:
        cols = list(BEV_OF_3D)
        iou = paired_rotated_bev_iou(d.boxes[di][:, cols], g.boxes[gi][:, cols])
    keep = iou > 0
    return di[keep], gi[keep], iou[keep]


def kitti_bev_ap(
    gt: Sequence[KittiFrameObjects],
    det: Sequence[KittiFrameObjects],
    classes: Sequence[str] = ("Car", "Pedestrian", "Cyclist"),
    min_overlap: float | Mapping[str, float] | None = None,
    metric: str = "bev",
) -> KittiBEVResult:
    """KITTI BEV or 3D AP (R40 and R11) per class and difficulty, as the official devkit (module docstring).

    Args:
        gt, det: ground truth and detections of each frame (``gt[i]`` and ``det[i]`` the same frame).
        classes: KITTI types to evaluate (case-insensitive).
        min_overlap: IoU a match must exceed, per class (a mapping) or for all (a float); default
            ``DEFAULT_MIN_OVERLAP`` (Car 0.7, Pedestrian 0.5, Cyclist 0.5; the devkit's for BEV
            and 3D alike).
        metric: ``"bev"`` (the rotated footprints' IoU) or ``"3d"`` (``paired_iou_3d`` of
            ``KittiFrameObjects.boxes_3d``); the matching and the AP are the same for both.

    Raises:
        ValueError: different numbers of frames, a missing or out-of-range min_overlap, an unknown
            metric, or a detection score that is not finite.
    """
    if metric not in METRICS:
        raise ValueError(f"metric must be one of {METRICS}, got {metric!r}")
    if len(gt) != len(det):
        raise ValueError(f"gt has {len(gt)} frames, det {len(det)}")
    classes = tuple(classes)
    overlaps = _resolve_min_overlap(classes, min_overlap)
    F = len(gt)
    g, d = _Flat.of(gt), _Flat.of(det)
    if d.score.numel() and not bool(torch.isfinite(d.score).all()):
        raise ValueError("detection scores must be finite")
    lowered = [c.lower() for c in classes]

    cls_gt = {c: g.is_name(c) for c in lowered}
    nbr_gt = {c: g.is_name(NEIGHBOUR_CLASSES.get(c)) for c in lowered}
    cls_det = {c: d.is_name(c) for c in lowered}
    g_keep = torch.zeros(len(g.names), dtype=torch.bool)
    d_keep = d.height.abs() < max(MIN_HEIGHT)
    for c in lowered:
        g_keep |= cls_gt[c] | nbr_gt[c]
        d_keep |= cls_det[c]
    pairs = _frame_pairs(g, d, g_keep, d_keep, F, metric)

    r40 = torch.full((len(classes), len(DIFFICULTIES)), math.nan, dtype=_F64)
    r11 = r40.clone()
    num_gt = torch.zeros(len(classes), len(DIFFICULTIES), dtype=torch.long)
    det_height = d.height.abs()
    for ci, c in enumerate(lowered):  # classes x difficulties: 9 turns
        for di in range(len(DIFFICULTIES)):
            hard = (g.occluded > MAX_OCCLUSION[di]) | (g.truncated > MAX_TRUNCATION[di]) | (g.height <= MIN_HEIGHT[di])
            ig_gt = torch.full((len(g.names),), -1, dtype=torch.long)
            ig_gt[nbr_gt[c] | (cls_gt[c] & hard)] = 1
            ig_gt[cls_gt[c] & ~hard] = 0
            ig_det = torch.where(det_height < MIN_HEIGHT[di], 1, torch.where(cls_det[c], 0, -1))
            num_gt[ci, di] = int((ig_gt == 0).sum())
            r40[ci, di], r11[ci, di] = _class_ap(g, d, pairs, ig_gt, ig_det, F, overlaps[ci])
    return KittiBEVResult(classes=classes, min_overlap=overlaps, ap_r40=r40, ap_r11=r11, num_gt=num_gt, metric=metric)

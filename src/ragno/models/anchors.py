"""Axis-aligned square anchors, their assignment to ground truth, and the box encoding (PointPillars baseline).

PAPER.md "PointPillars baseline (PP_)": one anchor per class at every output cell, an axis-aligned
square whose side is the diagonal of the original PointPillars prior box (Car 1.6 x 3.9 -> 4.22 m,
Pedestrian 0.6 x 0.8 -> 1.0 m, Cyclist 0.6 x 1.76 -> 1.86 m); no rotation (a square at 0 and 90
degrees is the same anchor). The ground-truth region of a box is, as everywhere in ragno, the square
of side sqrt(w^2 + l^2) centred on it.

Assignment, per class, as the original's ``AxisAlignedTargetAssigner`` / second.pytorch's target
assigner with the nearest axis-aligned IoU:

* an anchor whose best IoU with a box of its class is >= ``matched`` is positive, matched to that box;
* for each box, the anchors of its class that reach the box's own best IoU (all of them on a tie) are
  positive as well, if that IoU is > 0 ("each box gets its best anchor"); they regress towards the box
  they overlap most, as in the original;
* an anchor whose best IoU is < ``unmatched`` is negative, one in between is ignored (no loss).

Decision for ``IGNORE`` boxes (other types, KITTI Van is Car already): an anchor whose IoU with an
``IGNORE`` box reaches its class's ``unmatched`` threshold is not a negative (it is ignored unless a
class box makes it positive): a detection on an unknown object is not penalised, as in validation.

Encoding (SECOND's residual coder restricted to x, y and the side): for an anchor of centre
(xa, ya) and side sa, with diagonal da = sqrt(2) sa,
``dx = (xg - xa) / da``, ``dy = (yg - ya) / da``, ``ds = log(sg / sa)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import torch
from torch import Tensor

from ragno.data.grid import BEVGrid
from ragno.errors import ConfigError, DataError
from ragno.structures import IGNORE, Boxes

#: The original PointPillars prior boxes (width, length in m) and IoU thresholds (matched, unmatched).
PRIOR_BOXES: Mapping[str, tuple[float, float]] = {"Car": (1.6, 3.9), "Pedestrian": (0.6, 0.8), "Cyclist": (0.6, 1.76)}
THRESHOLDS: Mapping[str, tuple[float, float]] = {"Car": (0.6, 0.45), "Pedestrian": (0.5, 0.35), "Cyclist": (0.5, 0.35)}


@dataclass(frozen=True)
class AnchorSet:
    """One square anchor per class at every output cell of a grid.

    Attributes:
        x (Tensor[NXo]), y (Tensor[NYo]): output cell centres along x and along y (m).
        sides (Tensor[A]): anchor side per anchor type (m); A = number of classes.
        labels (Tensor[A], long): class index of each anchor type.
        matched (Tensor[A]), unmatched (Tensor[A]): IoU thresholds of each anchor type.
    """

    x: Tensor
    y: Tensor
    sides: Tensor
    labels: Tensor
    matched: Tensor
    unmatched: Tensor

    @property
    def num_types(self) -> int:
        return int(self.sides.shape[0])

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.x.shape[0]), int(self.y.shape[0])

    def centers(self) -> Tensor:
        """Tensor[N, 2]: the cell centres in [ix, iy] row-major order (N = NXo * NYo)."""
        gx, gy = torch.meshgrid(self.x, self.y, indexing="ij")
        return torch.stack([gx.reshape(-1), gy.reshape(-1)], dim=1)

    def boxes(self) -> Tensor:
        """Tensor[A, N, 4]: every anchor as (x_min, y_min, x_max, y_max)."""
        return square_boxes(self.centers()[None], self.sides[:, None].expand(-1, self.x.shape[0] * self.y.shape[0]))

    def to(self, device: torch.device | str) -> "AnchorSet":
        return AnchorSet(*(t.to(device) for t in (self.x, self.y, self.sides, self.labels, self.matched, self.unmatched)))


def anchor_spec(classes: Sequence[str], anchors: Mapping[str, Mapping] | None = None) -> list[tuple[float, float, float]]:
    """(side, matched, unmatched) of each class, in ``classes`` order.

    Args:
        classes: the dataset's class names (heatmap / anchor order).
        anchors: per class name ``{size: [w, l], matched: t1, unmatched: t0}``; None = the original's
            (``PRIOR_BOXES``, ``THRESHOLDS``). The anchor side is ``hypot(w, l)``.

    Raises:
        ConfigError: a class without an anchor, or bad sizes / thresholds.
    """
    out = []
    for c in classes:
        if anchors is None:
            if c not in PRIOR_BOXES:
                raise ConfigError(
                    f"arch.anchors: no default anchor for class {c!r} (defaults: {sorted(PRIOR_BOXES)}); give arch.anchors.{c}"
                )
            size, (t1, t0) = PRIOR_BOXES[c], THRESHOLDS[c]
        else:
            if c not in anchors:
                raise ConfigError(f"arch.anchors has no entry for class {c!r} (has: {sorted(anchors)})")
            a = anchors[c]
            size, t1, t0 = tuple(a["size"]), float(a["matched"]), float(a["unmatched"])
        if len(size) != 2 or min(size) <= 0:
            raise ConfigError(f"arch.anchors.{c}.size must be [width, length] > 0 (m), got {list(size)}")
        if not 0.0 <= t0 <= t1 <= 1.0 or t1 <= 0.0:
            raise ConfigError(f"arch.anchors.{c}: thresholds must satisfy 0 <= unmatched <= matched <= 1, matched > 0, got {t0}, {t1}")
        out.append((math.hypot(float(size[0]), float(size[1])), t1, t0))
    return out


def make_anchors(grid: BEVGrid, spec: Sequence[tuple[float, float, float]]) -> AnchorSet:
    """Anchors on ``grid``'s output cells from ``anchor_spec``'s (side, matched, unmatched) per class."""
    nx, ny = grid.out_shape
    xs, _ = grid.cell_center(torch.arange(nx), torch.zeros(nx, dtype=torch.long), out=True)
    _, ys = grid.cell_center(torch.zeros(ny, dtype=torch.long), torch.arange(ny), out=True)
    s = torch.tensor([a[0] for a in spec], dtype=torch.float32)
    return AnchorSet(
        x=xs,
        y=ys,
        sides=s,
        labels=torch.arange(len(spec), dtype=torch.long),
        matched=torch.tensor([a[1] for a in spec], dtype=torch.float32),
        unmatched=torch.tensor([a[2] for a in spec], dtype=torch.float32),
    )


def square_boxes(center: Tensor, side: Tensor) -> Tensor:
    """Tensor[..., 4] (x_min, y_min, x_max, y_max) of squares of ``center`` (Tensor[..., 2]) and ``side`` (Tensor[...])."""
    half = side[..., None] / 2
    return torch.cat([center - half, center + half], dim=-1)


def square_iou(a: Tensor, b: Tensor) -> Tensor:
    """IoU of axis-aligned boxes, broadcast over leading dimensions: a [..., N, 4], b [..., M, 4] -> [..., N, M]."""
    a, b = a[..., :, None, :], b[..., None, :, :]
    w = (torch.minimum(a[..., 2], b[..., 2]) - torch.maximum(a[..., 0], b[..., 0])).clamp(min=0)
    h = (torch.minimum(a[..., 3], b[..., 3]) - torch.maximum(a[..., 1], b[..., 1])).clamp(min=0)
    inter = w * h
    area_a = (a[..., 2] - a[..., 0]).clamp(min=0) * (a[..., 3] - a[..., 1]).clamp(min=0)
    area_b = (b[..., 2] - b[..., 0]).clamp(min=0) * (b[..., 3] - b[..., 1]).clamp(min=0)
    union = area_a + area_b - inter
    return torch.where(union > 0, inter / union.clamp(min=torch.finfo(union.dtype).tiny), torch.zeros_like(inter))


def encode(gt_center: Tensor, gt_side: Tensor, anchor_center: Tensor, anchor_side: Tensor) -> Tensor:
    """(dx, dy, ds) of ground-truth squares relative to anchors (module docstring), Tensor[..., 3].

    Args: centres Tensor[..., 2], sides Tensor[...] (m, > 0), broadcastable.
    """
    diag = anchor_side * math.sqrt(2.0)
    d = (gt_center - anchor_center) / diag[..., None]
    return torch.cat([d, torch.log(gt_side / anchor_side)[..., None]], dim=-1)


def decode_squares(delta: Tensor, anchor_center: Tensor, anchor_side: Tensor) -> tuple[Tensor, Tensor]:
    """Inverse of ``encode``: (centre Tensor[..., 2], side Tensor[...]) from (dx, dy, ds) Tensor[..., 3].

    ``ds`` is clamped to [-10, 10] (sides within e^-10..e^10 of the anchor's), so that an untrained
    network cannot produce infinite sides.
    """
    diag = anchor_side * math.sqrt(2.0)
    center = anchor_center + delta[..., :2] * diag[..., None]
    side = anchor_side * torch.exp(delta[..., 2].clamp(-10.0, 10.0))
    return center, side


@dataclass(frozen=True)
class AnchorTargets:
    """Anchor assignment of a batch.

    Attributes:
        positive (Tensor[B, A, N], bool), negative (Tensor[B, A, N], bool): the rest is ignored.
        regression (Tensor[B, A, N, 3]): (dx, dy, ds) towards the matched box, 0 off positives.
    """

    positive: Tensor
    negative: Tensor
    regression: Tensor

    @property
    def num_positive(self) -> Tensor:
        return self.positive.sum()


def _grouped(boxes: Sequence[Boxes], num_groups: int, device: torch.device) -> tuple[Tensor, Tensor, Tensor]:
    """Boxes padded per (sample, group): group = label for class boxes, ``num_groups`` for ``IGNORE`` boxes.

    Returns:
        center (Tensor[B, K + 1, G, 2]), side (Tensor[B, K + 1, G]) (padding: side 0, an empty square
        that overlaps nothing), valid (Tensor[B, K + 1, G], bool); K = ``num_groups``, G = the most
        boxes of one group in one sample.
    """
    B, K = len(boxes), num_groups
    sizes = [len(b) for b in boxes]
    if sum(sizes) == 0:
        empty = torch.zeros(B, K + 1, 0, device=device)
        return empty[..., None].expand(B, K + 1, 0, 2), empty, empty.bool()
    sample = torch.repeat_interleave(torch.arange(B), torch.tensor(sizes)).to(device)
    label = torch.cat([b.label for b in boxes]).to(device)
    bad = (label != IGNORE) & ((label < 0) | (label >= K))
    if bool(bad.any()):
        raise DataError(f"anchor assignment: box labels must be {IGNORE} (ignore) or in [0, {K}), got {label[bad].unique().tolist()}")
    group = torch.where(label == IGNORE, torch.full_like(label, K), label)
    key = sample * (K + 1) + group
    # Slot of each box within its (sample, group): its rank among the boxes of the same key.
    order = torch.sort(key, stable=True).indices
    counts = torch.bincount(key, minlength=B * (K + 1))
    start = torch.cumsum(counts, 0) - counts
    slot = torch.empty_like(order)
    slot[order] = torch.arange(order.shape[0], device=device) - start[key[order]]
    G = int(counts.max())
    # Non-finite sizes (possible on IGNORE boxes) become empty squares, which overlap nothing.
    cat_center = torch.cat([b.center[:, :2] for b in boxes]).to(device, torch.float32).nan_to_num(0.0, 0.0, 0.0)
    cat_side = torch.cat([b.diagonal for b in boxes]).to(device, torch.float32).nan_to_num(0.0, 0.0, 0.0)
    center = torch.zeros(B, K + 1, G, 2, device=device)
    side = torch.zeros(B, K + 1, G, device=device)
    valid = torch.zeros(B, K + 1, G, dtype=torch.bool, device=device)
    center[sample, group, slot] = cat_center
    side[sample, group, slot] = cat_side
    valid[sample, group, slot] = True
    return center, side, valid


def _overlap(lo_a: Tensor, hi_a: Tensor, lo_b: Tensor, hi_b: Tensor) -> Tensor:
    """Lengths of the overlaps of 1-D intervals, broadcast."""
    return (torch.minimum(hi_a, hi_b) - torch.maximum(lo_a, lo_b)).clamp(min=0)


def grid_iou(anchors: AnchorSet, center: Tensor, side: Tensor) -> Tensor:
    """IoU of every anchor with squares, per anchor type: Tensor[B, A, NXo * NYo, G].

    Args:
        center (Tensor[B, A, G, 2]), side (Tensor[B, A, G]): the squares each anchor type is compared
            with (side 0: an empty square, IoU 0).

    Anchors lie on a regular grid, so the overlap of an anchor and a square is the product of their
    overlaps along x (which depends on the anchor's column only) and along y (its row only): two small
    [B, A, NXo, G] and [B, A, NYo, G] tensors and one product instead of the full 2-D computation.
    """
    B, A, G = side.shape
    nx, ny = anchors.shape
    half_a = anchors.sides[None, :, None, None] / 2  # [1, A, 1, 1]
    half_g = side[:, :, None, :] / 2  # [B, A, 1, G]
    x, y = anchors.x[None, None, :, None], anchors.y[None, None, :, None]
    gx, gy = center[:, :, None, :, 0], center[:, :, None, :, 1]  # [B, A, 1, G]
    wx = _overlap(x - half_a, x + half_a, gx - half_g, gx + half_g)  # [B, A, NX, G]
    hy = _overlap(y - half_a, y + half_a, gy - half_g, gy + half_g)  # [B, A, NY, G]
    inter = wx[:, :, :, None, :] * hy[:, :, None, :, :]  # [B, A, NX, NY, G]
    areas = (anchors.sides**2)[None, :, None, None] + (side**2)[:, :, None, :]  # [B, A, 1, G]
    union = (areas[:, :, :, None, :] - inter).clamp_(min=torch.finfo(inter.dtype).tiny)
    return inter.div_(union).view(B, A, nx * ny, G)


def assign(anchors: AnchorSet, boxes: Sequence[Boxes]) -> AnchorTargets:
    """Positive, negative and ignored anchors of a batch and the positives' regression targets.

    Vectorised over samples, anchors and boxes: each anchor type is compared with the boxes of its
    own class only (padded per sample and class) and with the ``IGNORE`` boxes, through ``grid_iou``.
    See the module docstring for the rules.

    Args:
        anchors: the anchor set (on the boxes' device).
        boxes: ground truth per sample, LiDAR frame; labels in [0, A) or ``IGNORE``.

    Returns:
        AnchorTargets.
    """
    device = anchors.sides.device
    A, (nx, ny) = anchors.num_types, anchors.shape
    N, B = nx * ny, len(boxes)
    center, side, valid = _grouped(boxes, A, device)  # [B, A + 1, G, ...]; group A: IGNORE boxes
    # Each anchor type against the boxes of its class; padding (side 0) has IoU 0 with every anchor.
    cls_center, cls_side, cls_valid = center[:, anchors.labels], side[:, anchors.labels], valid[:, anchors.labels]
    positive = torch.zeros(B, A, N, dtype=torch.bool, device=device)
    negative = ~positive
    regression = torch.zeros(B, A, N, 3, device=device)
    if bool(cls_valid.any()):
        iou = grid_iou(anchors, cls_center, cls_side)  # [B, A, N, G]
        # An anchor with best IoU 0 may point at padding: it is neither positive nor forced (gt_best > 0).
        best, arg = iou.max(dim=3)  # [B, A, N]
        gt_best = iou.amax(dim=2, keepdim=True)  # [B, A, 1, G]: each box's best anchor IoU
        forced = ((iou == gt_best) & (gt_best > 0)).any(dim=3)  # [B, A, N]
        positive = (best >= anchors.matched[None, :, None]) | forced
        negative = (best < anchors.unmatched[None, :, None]) & ~positive
        # Regression towards each anchor's best box of its class.
        m_center = cls_center.gather(2, arg[..., None].expand(B, A, N, 2))
        m_side = cls_side.gather(2, arg)
        a_center = anchors.centers()[None, None]  # [1, 1, N, 2]
        a_side = anchors.sides[None, :, None].expand(B, A, N)
        enc = encode(m_center, m_side.clamp(min=1e-3), a_center, a_side)
        regression = torch.where(positive[..., None], enc, regression)
    if bool(valid[:, A].any()):
        ign_center = center[:, A:].expand(B, A, -1, 2)
        ign_side = side[:, A:].expand(B, A, -1)
        near_ignore = grid_iou(anchors, ign_center, ign_side).amax(dim=3)  # [B, A, N]
        negative = negative & ~(near_ignore >= anchors.unmatched[None, :, None])
    return AnchorTargets(positive, negative, regression)

"""The standard PointPillars, with yaw, as OpenPCDet configures it for KITTI (``model=pp_rot``).

The baseline a two-stage ragno is put beside: the same pillar encoder (``encoder=pfn``) and 2D
backbone as ``model=pp_all`` (``ragno.models.pointpillars``), and OpenPCDet's ``AnchorHeadSingle``
of ``tools/cfgs/kitti_models/pointpillar.yaml``:

* **Anchors**: per class and output cell two anchors, turned 0 and 90 degrees, of the class's mean
  size (l, w, h) with its bottom at the class's height (``ROT_ANCHORS``: Car 3.9 x 1.6 x 1.56 m,
  bottom -1.78 m; Pedestrian 0.8 x 0.6 x 1.73, Cyclist 1.76 x 0.6 x 1.73, bottom -0.6; LiDAR frame).
* **Targets** (``assign_rotated``): each anchor's best ground truth of its class by the *rotated*
  BEV IoU (``kitti_bev.paired_rotated_bev_iou``); positive at >= ``matched`` (Car 0.6, others 0.5),
  negative below ``unmatched`` (0.45, 0.35), and each box's best anchors forced positive; anchors on
  ``IGNORE`` boxes (IoU >= ``unmatched``) are never negatives, as in ``model=pp_all``.
* **Box coding** (SECOND's ``ResidualCoder``): ``dx = (x - xa) / da``, ``dy = (y - ya) / da``
  (``da`` the anchor's BEV diagonal), ``dz = (z - za) / ha``, ``log(l / la)``, ``log(w / wa)``,
  ``log(h / ha)``, ``dtheta = theta - theta_a``.
* **Loss** (``RotAnchorLoss``): sigmoid focal loss (alpha 0.25, gamma 2; weight 1) + smooth L1
  (beta 1/9; weight 2) on the seven residuals with the *sin difference* (the angle residual enters as
  ``sin(p) cos(t)`` against ``cos(p) sin(t)``, so a box turned by pi costs nothing) + the direction
  classifier's cross-entropy (2 bins, offset pi/4; weight 0.2), each over the positive anchors.
* **Head**: 1x1 convolutions to every class's logit per anchor (18 = 6 anchors x 3 classes), seven
  residuals per anchor (42) and two direction logits per anchor (12), as ``AnchorHeadSingle``; a
  positive anchor's focal-loss target is its class (one-hot), a negative's all zeros.
* **Decoding**: the ``pre_nms`` best anchors per sample (score = the best class's sigmoid, label =
  that class), their boxes, the heading turned by pi
  where the direction classifier says so (OpenPCDet's ``limit_period`` with ``dir_offset`` pi/4),
  class-aware rotated NMS at ``nms_iou`` (OpenPCDet's KITTI config: 0.01), then the ``top_k`` best.

``decode`` returns ``Proposals`` whose square is each box's BEV square (side = its diagonal, the
paper's measure) and which carry the box (``Proposals.box``), so ``ragno eval`` scores it by the
paper's measure and by KITTI's BEV and 3D AP, and ``ragno predict`` writes full KITTI label lines.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ragno.data.grid import BEVGrid
from ragno.errors import ConfigError, DataError
from ragno.evaluation.kitti_bev import BEV_OF_3D, paired_rotated_bev_iou, rotated_bev_iou
from ragno.models.decode import Proposals
from ragno.models.losses import LossOutput
from ragno.models.nms import nms
from ragno.models.pointpillars import bev_features, finish_head, pillar_backbone, sigmoid_focal_loss
from ragno.structures import CLASSES, IGNORE, Batch, Boxes

#: OpenPCDet's KITTI anchors (pointpillar.yaml ANCHOR_GENERATOR_CONFIG): size (l, w, h), bottom z, thresholds.
ROT_ANCHORS: Mapping[str, Mapping] = {
    "Car": {"size": [3.9, 1.6, 1.56], "bottom": -1.78, "matched": 0.6, "unmatched": 0.45},
    "Pedestrian": {"size": [0.8, 0.6, 1.73], "bottom": -0.6, "matched": 0.5, "unmatched": 0.35},
    "Cyclist": {"size": [1.76, 0.6, 1.73], "bottom": -0.6, "matched": 0.5, "unmatched": 0.35},
}
ROTATIONS: tuple[float, ...] = (0.0, math.pi / 2)
DIR_OFFSET = math.pi / 4  # OpenPCDet's DIR_OFFSET 0.78539
BN = {"eps": 1e-3}


@dataclass(frozen=True)
class RotAnchorSet:
    """The anchors of the output grid, type-major: anchor ``t * H * W + cell``.

    Attributes:
        boxes (Tensor[T * H * W, 7]): (x, y, z, l, w, h, yaw), z the centre.
        type_label (Tensor[T] long), matched (Tensor[T]), unmatched (Tensor[T]): per anchor type.
        shape: (H, W) of the output grid.
    """

    boxes: Tensor
    type_label: Tensor
    matched: Tensor
    unmatched: Tensor
    shape: tuple[int, int]

    @property
    def num_types(self) -> int:
        return int(self.type_label.shape[0])

    def per_anchor(self, t: Tensor) -> Tensor:
        """``t`` (Tensor[T]) repeated for every anchor of its type: Tensor[T * H * W]."""
        return t.repeat_interleave(self.shape[0] * self.shape[1])


def make_rot_anchors(grid: BEVGrid, classes: Sequence[str], anchors: Mapping[str, Mapping] | None = None) -> RotAnchorSet:
    """Two turned anchors per class on every output cell's centre (module docstring).

    Raises:
        ConfigError: a class without an anchor, or one whose size or thresholds do not make sense.
    """
    spec = dict(ROT_ANCHORS) if anchors is None else dict(anchors)
    H, W = grid.out_shape
    ix, iy = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    xc, yc = grid.cell_center(ix.reshape(-1), iy.reshape(-1), out=True)
    rows, labels, matched, unmatched = [], [], [], []
    for k, c in enumerate(classes):
        if c not in spec:
            raise ConfigError(f"arch.anchors has no anchor for class {c!r} (its classes: {', '.join(spec)})")
        a = spec[c]
        size, bottom = [float(v) for v in a["size"]], float(a["bottom"])
        t1, t0 = float(a["matched"]), float(a["unmatched"])
        if len(size) != 3 or min(size) <= 0 or not 0.0 <= t0 <= t1 <= 1.0:
            raise ConfigError(f"arch.anchors.{c}: size must be [l, w, h] > 0 and 0 <= unmatched <= matched <= 1, got {a}")
        for rot in ROTATIONS:
            n = xc.numel()
            box = torch.stack([xc.float(), yc.float(), torch.full((n,), bottom + size[2] / 2), *(torch.full((n,), s) for s in size),
                               torch.full((n,), rot)], 1)  # fmt: skip
            rows.append(box)
            labels.append(k)
            matched.append(t1)
            unmatched.append(t0)
    return RotAnchorSet(torch.cat(rows), torch.tensor(labels), torch.tensor(matched), torch.tensor(unmatched), (H, W))


def encode_boxes(gt: Tensor, anchors: Tensor) -> Tensor:
    """SECOND's residuals of boxes ``gt`` against ``anchors`` (both Tensor[..., 7]): Tensor[..., 7]."""
    da = torch.hypot(anchors[..., 3], anchors[..., 4])
    return torch.stack([
        (gt[..., 0] - anchors[..., 0]) / da, (gt[..., 1] - anchors[..., 1]) / da, (gt[..., 2] - anchors[..., 2]) / anchors[..., 5],
        *(torch.log(gt[..., i].clamp(min=1e-3) / anchors[..., i]) for i in (3, 4, 5)), gt[..., 6] - anchors[..., 6],
    ], dim=-1)  # fmt: skip


def decode_boxes(delta: Tensor, anchors: Tensor) -> Tensor:
    """The inverse of ``encode_boxes``."""
    da = torch.hypot(anchors[..., 3], anchors[..., 4])
    return torch.stack([
        delta[..., 0] * da + anchors[..., 0], delta[..., 1] * da + anchors[..., 1], delta[..., 2] * anchors[..., 5] + anchors[..., 2],
        *(delta[..., i].clamp(max=6.0).exp() * anchors[..., i] for i in (3, 4, 5)), delta[..., 6] + anchors[..., 6],
    ], dim=-1)  # fmt: skip


def limit_period(x: Tensor, offset: float = 0.5, period: float = math.pi) -> Tensor:
    """``x`` moved by whole periods into ``[-offset * period, (1 - offset) * period)`` (OpenPCDet's)."""
    return x - torch.floor(x / period + offset) * period


def direction_target(yaw: Tensor, bins: int = 2) -> Tensor:
    """OpenPCDet's direction class: which of ``bins`` turns of ``2 pi / bins`` holds ``yaw - DIR_OFFSET``."""
    rot = limit_period(yaw - DIR_OFFSET, 0.0, 2 * math.pi)
    return (rot / (2 * math.pi / bins)).floor().long().clamp(0, bins - 1)


@dataclass(frozen=True)
class RotTargets:
    """Per sample and anchor: positive / negative (Bool[B, N]), the residual targets (Tensor[B, N, 7])
    and the direction class (Tensor[B, N] long) of the matched box."""

    positive: Tensor
    negative: Tensor
    regression: Tensor
    direction: Tensor


def assign_rotated(anchors: RotAnchorSet, boxes: Sequence[Boxes]) -> RotTargets:
    """Rotated-IoU anchor targets (module docstring), one sample at a time (a handful per batch),
    every anchor and box of a sample at once; only anchor-box pairs within reach get an IoU."""
    A = anchors.boxes
    dev, N = A.device, A.shape[0]
    a_label = anchors.per_anchor(anchors.type_label.to(dev))
    t1, t0 = anchors.per_anchor(anchors.matched.to(dev)), anchors.per_anchor(anchors.unmatched.to(dev))
    reach = 0.5 * torch.hypot(A[:, 3], A[:, 4])
    cols = list(BEV_OF_3D)
    out_pos, out_neg, out_reg, out_dir = [], [], [], []
    for b in boxes:  # per sample
        b = b.to(dev) if hasattr(b, "to") else b
        center, size, yaw, label = b.center.to(dev), b.size.to(dev), b.yaw.to(dev), b.label.to(dev)
        G = center.shape[0]
        best = torch.zeros(N, device=dev)
        best_g = torch.zeros(N, dtype=torch.long, device=dev)
        on_ignore = torch.zeros(N, dtype=torch.bool, device=dev)
        forced = torch.zeros(N, dtype=torch.bool, device=dev)
        if G:
            gt7 = torch.cat([center, size, yaw[:, None]], 1)
            g_reach = 0.5 * torch.hypot(size[:, 0], size[:, 1])
            d = torch.cdist(A[:, :2].float(), center[:, :2].float())  # [N, G]
            same = (a_label[:, None] == label[None, :]) | (label[None, :] == IGNORE)
            ai, gi = ((d <= reach[:, None] + g_reach[None, :]) & same).nonzero(as_tuple=True)
            iou = torch.zeros(N, G, device=dev)
            iou[ai, gi] = paired_rotated_bev_iou(A[ai][:, cols], gt7[gi][:, cols]).float()
            ignore_col = label == IGNORE
            on_ignore = (iou[:, ignore_col] >= t0[:, None]).any(1) if bool(ignore_col.any()) else on_ignore
            cls_iou = iou.masked_fill(ignore_col[None, :], 0.0)
            best, best_g = cls_iou.max(dim=1)
            gt_best = cls_iou.max(dim=0).values  # [G]
            forced = ((cls_iou == gt_best[None, :]) & (gt_best[None, :] > 0)).any(1)
            target = encode_boxes(gt7[best_g], A)
            direction = direction_target(gt7[best_g, 6])
        else:
            target = torch.zeros(N, 7, device=dev)
            direction = torch.zeros(N, dtype=torch.long, device=dev)
        pos = (best >= t1) | forced
        neg = (best < t0) & ~pos & ~on_ignore
        out_pos.append(pos)
        out_neg.append(neg)
        out_reg.append(target)
        out_dir.append(direction)
    return RotTargets(torch.stack(out_pos), torch.stack(out_neg), torch.stack(out_reg), torch.stack(out_dir))


@dataclass(frozen=True)
class RotAnchorOutput:
    """Raw predictions: class logits Tensor[B, T, C, H, W] (every class per anchor, OpenPCDet's
    ``AnchorHeadSingle``), residuals Tensor[B, T, 7, H, W], direction
    logits Tensor[B, T, 2, H, W], and the anchors."""

    cls: Tensor
    box: Tensor
    dir: Tensor
    anchors: RotAnchorSet


def rotated_nms(boxes: Tensor, scores: Tensor, iou_threshold: float, valid: Tensor, labels: Tensor) -> Tensor:
    """Exact greedy class-aware NMS of rotated boxes (``nms.nms`` on the rotated BEV IoU).

    Args:
        boxes (Tensor[B, N, 7]), scores (Tensor[B, N]), valid (Bool[B, N]), labels (Tensor[B, N] long).
    """
    cols = list(BEV_OF_3D)

    def iou(sorted_boxes: Tensor) -> Tensor:
        return torch.stack([rotated_bev_iou(s[:, cols], s[:, cols]).to(sorted_boxes.dtype) for s in sorted_boxes])

    return nms(boxes, scores, iou_threshold, valid=valid, labels=labels, iou_fn=iou)


class PointPillarsRot(nn.Module):
    """PointPillars with yaw (module docstring): ``Batch`` -> ``RotAnchorOutput``; ``decode`` -> ``Proposals``.

    Args:
        encoder, grid, classes, width, layer_nums, layer_strides, upsample_strides, bn_momentum: as
            ``pointpillars.PointPillars`` (the same encoder and backbone: ``pointpillars.pillar_backbone``).
        anchors: per class ``{size: [l, w, h], bottom, matched, unmatched}`` (None: ``ROT_ANCHORS``).
        pre_nms: anchors per sample that enter NMS; nms_iou: the rotated NMS threshold (OpenPCDet's
            KITTI config: 0.01); min_score: proposals below it are dropped.
    """

    def __init__(
        self,
        encoder: nn.Module,
        grid: BEVGrid,
        classes: Sequence[str] = CLASSES,
        width: int = 64,
        layer_nums: Sequence[int] = (3, 5, 5),
        layer_strides: Sequence[int] = (2, 2, 2),
        upsample_strides: Sequence[int] = (1, 2, 4),
        anchors: Mapping[str, Mapping] | None = None,
        pre_nms: int = 1000,
        nms_iou: float = 0.01,
        min_score: float = 0.0,
        bn_momentum: float = 0.01,
    ) -> None:
        super().__init__()
        self.encoder = encoder
        self.backbone = pillar_backbone(encoder, grid, width, layer_nums, layer_strides, upsample_strides)
        self.grid, self.classes = grid, tuple(classes)
        a = make_rot_anchors(grid, self.classes, anchors)
        self.register_buffer("anchor_boxes", a.boxes, persistent=False)
        self.register_buffer("anchor_type_label", a.type_label, persistent=False)
        self.register_buffer("anchor_matched", a.matched, persistent=False)
        self.register_buffer("anchor_unmatched", a.unmatched, persistent=False)
        self.num_anchors = a.num_types
        c = self.backbone.out_channels
        self.cls_head = nn.Conv2d(c, self.num_anchors * len(self.classes), 1)  # every class's logit per anchor
        self.box_head = nn.Conv2d(c, self.num_anchors * 7, 1)
        self.dir_head = nn.Conv2d(c, self.num_anchors * 2, 1)
        nn.init.constant_(self.cls_head.bias, -4.595)  # every anchor starts at score 0.01
        nn.init.normal_(self.box_head.weight, std=1e-3)
        nn.init.zeros_(self.box_head.bias)
        self.pre_nms, self.nms_iou, self.min_score = int(pre_nms), float(nms_iou), float(min_score)
        self.num_classes = len(self.classes)
        finish_head(self, pre_nms, nms_iou, bn_momentum)

    @property
    def anchors(self) -> RotAnchorSet:
        shape = tuple(self.grid.out_shape)
        return RotAnchorSet(self.anchor_boxes, self.anchor_type_label, self.anchor_matched, self.anchor_unmatched, shape)

    def forward(self, batch: Batch) -> RotAnchorOutput:
        x = bev_features(self.encoder, self.backbone, self.grid, batch)
        (H, W), B, T, C = self.grid.out_shape, x.shape[0], self.num_anchors, len(self.classes)
        return RotAnchorOutput(self.cls_head(x).reshape(B, T, C, H, W), self.box_head(x).reshape(B, T, 7, H, W),
                               self.dir_head(x).reshape(B, T, 2, H, W), self.anchors)  # fmt: skip

    def decode(self, out: RotAnchorOutput, grid: BEVGrid | None = None, top_k: int = 20) -> list[Proposals]:
        """Boxes per sample: best ``pre_nms`` anchors -> boxes (direction applied) -> rotated NMS -> best ``top_k``."""
        if top_k < 1:
            raise ConfigError(f"decode option top_k must be >= 1, got {top_k}")
        anchors = out.anchors
        B, T, C, H, W = out.cls.shape
        n = T * H * W
        scores, labels = torch.sigmoid(out.cls.float()).permute(0, 1, 3, 4, 2).reshape(B, n, C).max(dim=2)
        deltas = out.box.float().permute(0, 1, 3, 4, 2).reshape(B, n, 7)
        dirs = out.dir.float().permute(0, 1, 3, 4, 2).reshape(B, n, 2)
        k = min(self.pre_nms, n)
        val, idx = scores.topk(k, dim=1)
        a = anchors.boxes[idx]  # [B, k, 7]
        box = decode_boxes(deltas.gather(1, idx[..., None].expand(B, k, 7)), a)
        d = dirs.gather(1, idx[..., None].expand(B, k, 2)).argmax(-1)
        rot = limit_period(box[..., 6] - DIR_OFFSET, 0.0, math.pi)
        yaw = limit_period(rot + DIR_OFFSET + math.pi * d.to(rot.dtype), 0.5, 2 * math.pi)
        box = torch.cat([box[..., :6], yaw[..., None]], -1)
        label = labels.gather(1, idx)
        keep = rotated_nms(box, val, self.nms_iou, valid=val >= self.min_score, labels=label)
        rank = torch.cumsum(keep.long(), dim=1)
        keep &= rank <= int(top_k)
        side = torch.hypot(box[..., 3], box[..., 4])
        return [Proposals(box[b, keep[b], :2], side[b][keep[b]], val[b][keep[b]], label[b][keep[b]], box=box[b][keep[b]]) for b in range(B)]


def sin_difference(pred: Tensor, target: Tensor) -> tuple[Tensor, Tensor]:
    """SECOND's sin difference: the angle column (last) of both replaced by ``sin(p) cos(t)`` and
    ``cos(p) sin(t)``, whose difference is ``sin(p - t)``: zero for a box turned by pi."""
    p, t = pred[..., 6:7], target[..., 6:7]
    return torch.cat([pred[..., :6], torch.sin(p) * torch.cos(t)], -1), torch.cat([target[..., :6], torch.cos(p) * torch.sin(t)], -1)


class RotAnchorLoss(nn.Module):
    """``(RotAnchorOutput, Batch) -> LossOutput`` (module docstring): focal + smooth L1 with the sin
    difference + direction cross-entropy, each over the positive anchors (>= 1).

    Args:
        cls_weight, reg_weight, dir_weight: the terms' weights (OpenPCDet's KITTI config: 1, 2, 0.2).
        alpha, gamma: the focal loss's; smooth_l1_beta: smooth L1's (1/9).
    """

    def __init__(self, cls_weight: float = 1.0, reg_weight: float = 2.0, dir_weight: float = 0.2, alpha: float = 0.25,
                 gamma: float = 2.0, smooth_l1_beta: float = 1.0 / 9.0) -> None:  # fmt: skip
        super().__init__()
        if min(cls_weight, reg_weight, dir_weight, smooth_l1_beta, gamma) < 0 or not 0.0 <= alpha <= 1.0:
            raise ConfigError("loss options cls_weight, reg_weight, dir_weight, gamma, smooth_l1_beta must be >= 0 and alpha in [0, 1]")
        self.w = (float(cls_weight), float(reg_weight), float(dir_weight))
        self.alpha, self.gamma, self.beta = float(alpha), float(gamma), float(smooth_l1_beta)

    def forward(self, pred: RotAnchorOutput, batch: Batch) -> LossOutput:
        if not isinstance(pred, RotAnchorOutput):
            raise ConfigError(f"loss=RotAnchorLoss needs model=pp_rot's output, got {type(pred).__name__}")
        B, T, C, H, W = pred.cls.shape
        if len(batch.boxes) != B:
            raise DataError(f"loss: {len(batch.boxes)} box lists for a batch of {B}")
        t = assign_rotated(pred.anchors, batch.boxes)
        n = T * H * W
        logits = pred.cls.float().permute(0, 1, 3, 4, 2).reshape(B, n, C)
        pos = t.positive
        norm = pos.sum().float().clamp(min=1)
        weight = (pos | t.negative).float()[..., None]
        a_label = pred.anchors.per_anchor(pred.anchors.type_label.to(logits.device))
        onehot = F.one_hot(a_label, C).float()[None] * pos[..., None].float()  # a positive anchor: its class (= its box's)
        cls = (sigmoid_focal_loss(logits, onehot, self.alpha, self.gamma) * weight).sum() / norm
        deltas = pred.box.float().permute(0, 1, 3, 4, 2).reshape(B, n, 7)
        p, q = sin_difference(deltas[pos], t.regression[pos])
        reg = F.smooth_l1_loss(p, q, reduction="sum", beta=self.beta) / norm
        dirs = pred.dir.float().permute(0, 1, 3, 4, 2).reshape(B, n, 2)
        direction = F.cross_entropy(dirs[pos], t.direction[pos], reduction="sum") / norm
        wc, wr, wd = self.w
        return LossOutput(total=wc * cls + wr * reg + wd * direction, cls=cls, reg=reg, num_positive=pos.sum().float())

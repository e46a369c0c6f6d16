"""The second stage: an oriented 3D box and an IoU-following confidence for each proposal.

R-AGNO-RPN is the first stage of a two-stage detector (the paper's future work): its proposals are
axis-aligned squares on a 0.5 m output grid, without height, heading or a box. This stage turns each
of the top-K proposals into a box (x, y, z, l, w, h, yaw) in the LiDAR frame.

Design, and why
---------------
* **The points of the proposal, in its own frame** (PointRCNN's canonical RoI pooling, Frustum
  PointNet's box estimation). A proposal carries no heading, so its frame is the square's: centred
  on it, axes along the LiDAR's, vertical z kept. The raw points inside the square enlarged by
  ``margin`` (a ratio of the side: the squares are up to a cell off and often too small, PAPER.md /
  real.md) are what a box needs: the heading and the height are in their shape, which the RPN's BEV
  maps (stride 4 of 0.125 m cells, max-pooled over heights) have averaged away. The RPN's
  proposals are sparse (20-40 per sample), so a PointNet over a fixed number of points per proposal
  is cheap; PV-RCNN's keypoint set abstraction or CenterPoint's second stage (bilinear BEV features
  at the box's centre and edge midpoints) need a first-stage box whose edges are known, which the
  square is not.
* **Context from the RPN**: the finest BEV map of the RPN's pyramid, sampled bilinearly at the
  proposal's centre (as CenterPoint's second stage reads its BEV map), is concatenated to the pooled
  point feature; for image models the pyramid already holds the image features fused per voxel, so
  the image reaches the stage through it.
* **Point features**: (x - cx, y - cy, z, intensity) and (x - cx, y - cy) over the enlarged half
  side; ``num_points`` of them per proposal (drawn at random among the points inside in training,
  by a fixed generator in evaluation, so evaluation is deterministic); a shared MLP, a max over the
  valid points (a proposal without points keeps a zero feature and says so by its log point count).
* **Box coding** (SECOND / PointPillars' residuals on a per-class mean box): centre
  ``(x - cx) / d_a``, ``(y - cy) / d_a`` with ``d_a`` the mean box's BEV diagonal, ``(z - z_a) / h_a``,
  sizes ``log(l / l_a)`` etc. The mean boxes (``MEAN_BOXES``, LiDAR frame) are a starting point; the
  stage learns the offsets.
* **Heading, its ambiguity handled** (Frustum PointNet's bins, SECOND's direction classifier): the
  box's axis ``yaw mod pi`` (what the IoU depends on) is classified into ``heading_bins`` bins of
  ``pi / heading_bins`` with a residual in the bin (in bin widths, ``[-0.5, 0.5]``), and which way
  along the axis the box faces is a separate binary logit. A box seen end-on cannot be told front
  from back by its points; the IoU does not care, and only the direction logit is unsure then.
* **Confidence that follows the IoU** (PV-RCNN's / CenterPoint's IoU-guided score): a logit whose
  target is ``clamp(2 IoU - 0.5, 0, 1)``, IoU the 3D IoU of the stage's own (detached) box with its
  ground truth (0 for background), binary cross-entropy on every proposal not matched to an
  ``IGNORE`` box. The final score is ``sqrt(rpn_score * sigmoid(iou_logit))``.

Targets (``assign``)
--------------------
Each proposal is matched to the class box of its sample with the highest IoU between the proposal's
square and the box's BEV square (side = the box's diagonal: the paper's measure, ``metrics.py``); it
is foreground when that IoU >= ``fg_iou`` and the labels agree, ignored when its best box at that
IoU is an ``IGNORE`` box, background otherwise. In training, ``jitter`` noisy squares around every
class box join the RPN's proposals (PointRCNN's RoI augmentation), so that the stage sees
foreground from the first step, when the RPN proposes nothing useful yet.

Losses (``RefineLoss``)
-----------------------
smooth-L1 on the six residuals, cross-entropy on the heading bin, smooth-L1 on the residual of the
true bin, binary cross-entropy on the direction (foreground only, each averaged over the foreground
proposals) and binary cross-entropy on the IoU target (averaged over all non-ignored proposals).

Everything is vectorised over proposals and points (one ``topk`` picks every proposal's points) and
runs the same on CPU and CUDA.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ragno.errors import ConfigError
from ragno.evaluation.kitti_bev import paired_iou_3d
from ragno.models.anchors import square_boxes, square_iou
from ragno.structures import IGNORE, Boxes

#: per class: mean box (length, width, height, centre z) in the LiDAR frame (KITTI's sensor 1.73 m
#: above the road; nuScenes' 1.84 m: the stage learns the offset).
MEAN_BOXES: Mapping[str, tuple[float, float, float, float]] = {
    "Car": (3.9, 1.6, 1.56, -1.0),
    "Pedestrian": (0.8, 0.6, 1.73, -0.6),
    "Cyclist": (1.76, 0.6, 1.73, -0.6),
}
#: point features: dx, dy, z, intensity, dx / half, dy / half.
POINT_FEATURES = 6


@dataclass(frozen=True)
class RoIs:
    """The proposals the stage refines, all samples together.

    Attributes:
        center (Tensor[R, 2]): square centre (x, y), LiDAR frame (m).
        side (Tensor[R]): square side (m).
        score (Tensor[R]): the RPN's score (1 for a training jitter of a ground truth).
        label (Tensor[R] long): class index.
        sample (Tensor[R] long): sample index in the batch.
    """

    center: Tensor
    side: Tensor
    score: Tensor
    label: Tensor
    sample: Tensor

    def __len__(self) -> int:
        return int(self.score.shape[0])

    @staticmethod
    def cat(parts: Sequence["RoIs"]) -> "RoIs":
        return RoIs(*(torch.cat([getattr(p, f) for p in parts]) for f in ("center", "side", "score", "label", "sample")))


@dataclass(frozen=True)
class RefineOutput:
    """Raw predictions per RoI.

    Attributes:
        rois: what was refined.
        residual (Tensor[R, 6]): centre, height and size residuals (module docstring).
        bin_logits (Tensor[R, nb]), bin_residual (Tensor[R, nb]): heading axis bins and residuals.
        dir_logit (Tensor[R]): > 0 when the box faces the second half turn (``yaw = axis + pi``).
        iou_logit (Tensor[R]): the confidence's logit.
        num_points (Tensor[R] long): points found inside the enlarged square.
    """

    rois: RoIs
    residual: Tensor
    bin_logits: Tensor
    bin_residual: Tensor
    dir_logit: Tensor
    iou_logit: Tensor
    num_points: Tensor


def _roi_cells(rois: RoIs, half: Tensor, cell: float) -> tuple[tuple[Tensor, Tensor, Tensor], Tensor]:
    """The cells (sample, ix, iy) that each RoI square (half side ``half``) touches, and the RoI of each."""
    span = int(torch.ceil(2 * half.max() / cell)) + 1  # cells per axis a square can touch
    lo = torch.floor((rois.center - half[:, None]) / cell).long()  # [R, 2]
    hi = torch.floor((rois.center + half[:, None]) / cell).long()
    off = torch.arange(span, device=rois.center.device)
    cx, cy = lo[:, 0, None] + off, lo[:, 1, None] + off  # [R, span]
    ok = (cx <= hi[:, 0, None])[:, :, None] & (cy <= hi[:, 1, None])[:, None, :]  # [R, span, span]
    shape = ok.shape
    sample = rois.sample[:, None, None].expand(shape)[ok]
    roi = torch.arange(len(rois), device=rois.center.device)[:, None, None].expand(shape)[ok]
    return (sample, cx[:, :, None].expand(shape)[ok], cy[:, None, :].expand(shape)[ok]), roi


def gather_points(
    points: Tensor, point_sample: Tensor, rois: RoIs, half: Tensor, num: int, generator: torch.Generator | None = None,
    cell: float = 1.0,
) -> tuple[Tensor, Tensor, Tensor]:  # fmt: skip
    """The points of each RoI's sample inside its square of half side ``half``, ``num`` per RoI.

    Sparse and vectorised: the (point, RoI) pairs whose ``cell``-metre BEV cell the square touches are
    found through a dense table over the squares' cells (one lookup per point; the pairs follow the points
    near the proposals, not the scan), tested exactly, and each RoI keeps ``num`` of its points in the order
    of a random draw.

    Args:
        points (Tensor[P, 4]): every sample's points; point_sample (Tensor[P] long): their sample.
        rois: the RoIs (their ``center`` and ``sample``); half (Tensor[R]): half the enlarged side.
        num: points kept per RoI (a random subset of those inside when there are more).
        generator: the random draw's generator (None: the global one).

    Returns:
        picked (Tensor[R, num, 4]), valid (Bool[R, num]), count (Tensor[R] long: points inside).
    """
    R, dev = len(rois), points.device
    picked = points.new_zeros(R, num, points.shape[1])
    valid = torch.zeros(R, num, dtype=torch.bool, device=dev)
    if points.shape[0] == 0 or R == 0:
        return picked, valid, torch.zeros(R, dtype=torch.long, device=dev)
    (cs, cx, cy), roi_of_cell = _roi_cells(rois, half, cell)
    # a dense table over the cells' bounding box: for each cell, the range of its RoIs in the sorted list
    x0, y0 = cx.min(), cy.min()
    gx, gy = int(cx.max() - x0) + 1, int(cy.max() - y0) + 1
    dense = (cs * gx + (cx - x0)) * gy + (cy - y0)
    order = torch.argsort(dense)
    roi_of_key = roi_of_cell[order]
    per_cell = torch.bincount(dense, minlength=int(rois.sample.max() + 1) * gx * gy)
    start = per_cell.cumsum(0) - per_cell
    ij = torch.floor(points[:, :2] / cell).long()
    ix, iy = ij[:, 0] - x0, ij[:, 1] - y0
    near = (ix >= 0) & (ix < gx) & (iy >= 0) & (iy < gy) & (point_sample <= rois.sample.max())
    candidates = near.nonzero().squeeze(1)
    cell_of = (point_sample[candidates] * gx + ix[candidates]) * gy + iy[candidates]
    left, n = start[cell_of], per_cell[cell_of]  # RoIs whose square touches each candidate point's cell
    point = torch.repeat_interleave(candidates, n)
    first = n.cumsum(0) - n
    which = torch.repeat_interleave(torch.arange(len(candidates), device=dev), n)
    roi = roi_of_key[left[which] + torch.arange(len(point), device=dev) - first[which]]
    inside = ((points[point, :2] - rois.center[roi]).abs() <= half[roi, None]).all(1)
    point, roi = point[inside], roi[inside]
    count = torch.bincount(roi, minlength=R)
    draw = torch.rand(len(roi), device=dev) if generator is None else torch.rand(len(roi), generator=generator).to(dev)
    by_draw = torch.argsort(draw, descending=True)
    by_roi = by_draw[torch.argsort(roi[by_draw], stable=True)]  # grouped by RoI, each group by decreasing draw
    point, roi = point[by_roi], roi[by_roi]
    rank = torch.arange(len(roi), device=dev) - (count.cumsum(0) - count)[roi]
    take = rank < num
    picked[roi[take], rank[take]] = points[point[take]]
    valid[roi[take], rank[take]] = True
    return picked, valid, count


class PointRefiner(nn.Module):
    """The second stage (module docstring).

    Args:
        classes: class names, in heatmap channel order (their ``mean_boxes``).
        context_channels: channels of the BEV map sampled at the proposal centre (0: none).
        num_points: points per proposal.
        margin: the square is enlarged by this ratio of its side before its points are taken.
        width: the point MLP's width (the pooled feature has 2 ``width`` channels).
        heading_bins: bins of the heading axis over [0, pi).
        mean_boxes: per class (l, w, h, z); default ``MEAN_BOXES``.
    """

    def __init__(
        self,
        classes: Sequence[str],
        context_channels: int = 0,
        num_points: int = 128,
        margin: float = 1.5,
        width: int = 64,
        heading_bins: int = 12,
        mean_boxes: Mapping[str, Sequence[float]] | None = None,
    ) -> None:
        super().__init__()
        boxes = dict(MEAN_BOXES) if mean_boxes is None else {k: tuple(float(x) for x in v) for k, v in mean_boxes.items()}
        missing = [c for c in classes if c not in boxes]
        if missing:
            raise ConfigError(f"refine.mean_boxes has no mean box (l, w, h, z) for class {missing[0]!r}")
        if margin < 1.0 or num_points < 1 or heading_bins < 1:
            raise ConfigError(f"refine: margin >= 1, num_points >= 1 and heading_bins >= 1 needed, got {margin}, {num_points}, "
                              f"{heading_bins}")  # fmt: skip
        self.classes = tuple(classes)
        self.num_points, self.margin, self.heading_bins = int(num_points), float(margin), int(heading_bins)
        self.context_channels = int(context_channels)
        self.register_buffer("mean_box", torch.tensor([boxes[c][:4] for c in classes], dtype=torch.float32), persistent=False)
        w = int(width)
        self.point_mlp = nn.Sequential(
            nn.Conv1d(POINT_FEATURES, w, 1, bias=False), nn.BatchNorm1d(w), nn.ReLU(inplace=True),
            nn.Conv1d(w, 2 * w, 1, bias=False), nn.BatchNorm1d(2 * w), nn.ReLU(inplace=True),
        )  # fmt: skip
        roi_in = 2 * w + len(self.classes) + 2 + self.context_channels
        self.roi_mlp = nn.Sequential(nn.Linear(roi_in, 4 * w), nn.ReLU(inplace=True), nn.Linear(4 * w, 4 * w), nn.ReLU(inplace=True))
        nb = self.heading_bins
        self.out = nn.Linear(4 * w, 6 + 2 * nb + 2)
        nn.init.normal_(self.out.weight, std=1e-3)
        nn.init.zeros_(self.out.bias)

    def forward(self, points: Tensor, point_sample: Tensor, rois: RoIs, context: Tensor | None = None) -> RefineOutput:
        """Raw predictions for ``rois``.

        Args:
            points (Tensor[P, 4]), point_sample (Tensor[P] long): every sample's points and sample index.
            rois: the proposals to refine.
            context (Tensor[R, context_channels] | None): the RPN's BEV feature at each centre.
        """
        # in evaluation the same points every time the same frame is scored (a CPU generator: the
        # same draw on every device)
        gen = None if self.training else torch.Generator().manual_seed(0)
        half = rois.side.clamp(min=0.5) * self.margin / 2
        picked, valid, count = gather_points(points, point_sample, rois, half, self.num_points, gen)
        rel = picked[..., :2] - rois.center[:, None, :]
        feats = torch.cat([rel, picked[..., 2:4], rel / half[:, None, None]], dim=-1)  # [R, N, 6]
        feats = feats * valid[..., None]
        h = self.point_mlp(feats.transpose(1, 2))  # [R, 2w, N]
        h = h.masked_fill(~valid[:, None, :], -math.inf).amax(dim=2)
        h = torch.where(torch.isfinite(h), h, torch.zeros_like(h))
        parts = [h, F.one_hot(rois.label, len(self.classes)).to(h.dtype), rois.side.clamp(min=1e-3).log()[:, None],
                 torch.log1p(count.to(h.dtype))[:, None] / 5]  # fmt: skip
        if self.context_channels:
            if context is None:
                raise ValueError(f"PointRefiner was built with context_channels={self.context_channels} and got no context")
            parts.append(context.to(h.dtype))
        y = self.out(self.roi_mlp(torch.cat(parts, dim=1)))
        nb = self.heading_bins
        return RefineOutput(rois, y[:, :6], y[:, 6 : 6 + nb], y[:, 6 + nb : 6 + 2 * nb], y[:, -2], y[:, -1], count)

    # ------------------------------------------------------------------ coding

    def _mean(self, label: Tensor) -> tuple[Tensor, Tensor]:
        mb = self.mean_box[label]  # [R, 4] l, w, h, z
        return mb, torch.hypot(mb[:, 0], mb[:, 1])

    def encode(self, rois: RoIs, center: Tensor, size: Tensor, yaw: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Targets of boxes (centre [R, 3], size [R, 3], yaw [R]) for ``rois``: residual [R, 6],
        bin [R] long, bin residual [R], direction [R] float (1 for the second half turn)."""
        mb, diag = self._mean(rois.label)
        offset = torch.stack([(center[:, 0] - rois.center[:, 0]) / diag, (center[:, 1] - rois.center[:, 1]) / diag,
                              (center[:, 2] - mb[:, 3]) / mb[:, 2]], dim=1)  # fmt: skip
        res = torch.cat([offset, (size.clamp(min=1e-3) / mb[:, :3]).log()], dim=1)
        step = math.pi / self.heading_bins
        full = torch.remainder(yaw, 2 * math.pi)
        axis = torch.remainder(full, math.pi)
        b = (axis / step).floor().clamp(0, self.heading_bins - 1)
        return res, b.long(), axis / step - b - 0.5, (full >= math.pi).to(res.dtype)

    def decode(self, out: RefineOutput) -> tuple[Tensor, Tensor, Tensor]:
        """Boxes of the predictions: centre [R, 3], size [R, 3], yaw [R] in (-pi, pi]."""
        rois = out.rois
        mb, diag = self._mean(rois.label)
        r = out.residual.float()
        center = torch.stack([rois.center[:, 0] + r[:, 0] * diag, rois.center[:, 1] + r[:, 1] * diag, mb[:, 3] + r[:, 2] * mb[:, 2]], 1)
        size = mb[:, :3] * r[:, 3:6].clamp(max=4.0).exp()
        b = out.bin_logits.argmax(1)
        res = out.bin_residual.float().gather(1, b[:, None]).squeeze(1).clamp(-0.5, 0.5)
        axis = (b.to(r.dtype) + 0.5 + res) * (math.pi / self.heading_bins)
        yaw = axis + math.pi * (out.dir_logit > 0).to(r.dtype)
        yaw = torch.atan2(torch.sin(yaw), torch.cos(yaw))
        return center, size, yaw

    def score(self, out: RefineOutput) -> Tensor:
        """The final confidence: sqrt(rpn score x sigmoid(iou logit))."""
        return torch.sqrt(out.rois.score.clamp(min=0) * torch.sigmoid(out.iou_logit.float()))


@dataclass(frozen=True)
class Assignment:
    """Each RoI's ground truth (``assign``).

    Attributes:
        foreground (Bool[R]), ignored (Bool[R]): the RoI's role.
        center (Tensor[R, 3]), size (Tensor[R, 3]), yaw (Tensor[R]): its box (zeros where none).
    """

    foreground: Tensor
    ignored: Tensor
    center: Tensor
    size: Tensor
    yaw: Tensor


def assign(rois: RoIs, boxes: Sequence[Boxes], fg_iou: float = 0.3) -> Assignment:
    """Match every RoI to the box of its sample whose BEV square overlaps its square most (module docstring)."""
    dev, R = rois.center.device, len(rois)
    counts = torch.tensor([len(b) for b in boxes], device=dev, dtype=torch.long)
    zeros3 = torch.zeros(R, 3, device=dev)
    if R == 0 or int(counts.sum()) == 0:
        none = torch.zeros(R, dtype=torch.bool, device=dev)
        return Assignment(none, none.clone(), zeros3, zeros3.clone(), torch.zeros(R, device=dev))
    center = torch.cat([b.center.to(dev) for b in boxes])
    size = torch.cat([b.size.to(dev) for b in boxes])
    yaw = torch.cat([b.yaw.to(dev) for b in boxes])
    label = torch.cat([b.label.to(dev) for b in boxes])
    sample = torch.repeat_interleave(torch.arange(len(boxes), device=dev), counts)
    gt_sq = square_boxes(center[:, :2], torch.hypot(size[:, 0], size[:, 1]))
    iou = square_iou(square_boxes(rois.center, rois.side), gt_sq)  # [R, G]
    iou = torch.where(rois.sample[:, None] == sample[None, :], iou, torch.zeros_like(iou))
    best, g = iou.max(dim=1)
    hit = best >= fg_iou
    ignored = hit & (label[g] == IGNORE)
    foreground = hit & (label[g] == rois.label)
    return Assignment(foreground, ignored, center[g], size[g], yaw[g])


def jitter_rois(boxes: Sequence[Boxes], copies: int, shift: float = 0.3, scale: tuple[float, float] = (0.8, 1.25)) -> RoIs:
    """``copies`` noisy squares around every class box (training only): centre + N(0, shift x side),
    side = the box's diagonal x U(scale); score 1."""
    dev = boxes[0].center.device if boxes else torch.device("cpu")
    counts = torch.tensor([int((b.label >= 0).sum()) for b in boxes], device=dev, dtype=torch.long)
    keep = [b.label >= 0 for b in boxes]
    center = torch.cat([b.center[k, :2] for b, k in zip(boxes, keep)]) if boxes else torch.zeros(0, 2, device=dev)
    diag = torch.cat([torch.hypot(b.size[k, 0], b.size[k, 1]) for b, k in zip(boxes, keep)]) if boxes else torch.zeros(0, device=dev)
    label = torch.cat([b.label[k] for b, k in zip(boxes, keep)]) if boxes else torch.zeros(0, dtype=torch.long, device=dev)
    sample = torch.repeat_interleave(torch.arange(len(boxes), device=dev), counts)
    center, diag, label, sample = (t.repeat_interleave(copies, dim=0) for t in (center, diag, label, sample))
    side = diag * torch.empty_like(diag).uniform_(*scale)
    center = center + torch.randn_like(center) * shift * side[:, None]
    return RoIs(center, side, torch.ones_like(side), label, sample)


@dataclass(frozen=True)
class RefineLosses:
    """The stage's loss terms (each a scalar) and their sum ``total``."""

    total: Tensor
    box: Tensor
    heading: Tensor
    direction: Tensor
    iou: Tensor
    num_foreground: int


class RefineLoss(nn.Module):
    """The stage's losses (module docstring). ``fg_iou``: the foreground threshold of ``assign``."""

    def __init__(self, fg_iou: float = 0.3, weight_box: float = 1.0, weight_heading: float = 1.0,
                 weight_direction: float = 0.2, weight_iou: float = 1.0) -> None:  # fmt: skip
        super().__init__()
        self.fg_iou = float(fg_iou)
        self.w = (float(weight_box), float(weight_heading), float(weight_direction), float(weight_iou))

    def forward(self, refiner: PointRefiner, out: RefineOutput, boxes: Sequence[Boxes]) -> RefineLosses:
        a = assign(out.rois, boxes, self.fg_iou)
        fg = a.foreground
        n_fg = int(fg.sum())
        zero = out.residual.sum() * 0.0
        if n_fg:
            rois_fg = RoIs(*(getattr(out.rois, f)[fg] for f in ("center", "side", "score", "label", "sample")))
            res_t, bin_t, binres_t, dir_t = refiner.encode(rois_fg, a.center[fg], a.size[fg], a.yaw[fg])
            box = F.smooth_l1_loss(out.residual[fg].float(), res_t, beta=1 / 9, reduction="sum") / n_fg
            heading = F.cross_entropy(out.bin_logits[fg].float(), bin_t, reduction="sum") / n_fg
            res_pred = out.bin_residual[fg].float().gather(1, bin_t[:, None]).squeeze(1)
            heading = heading + F.smooth_l1_loss(res_pred, binres_t, beta=1 / 9, reduction="sum") / n_fg
            direction = F.binary_cross_entropy_with_logits(out.dir_logit[fg].float(), dir_t, reduction="sum") / n_fg
        else:
            box = heading = direction = zero
        with torch.no_grad():
            c, s, y = refiner.decode(out)
            iou = torch.zeros(len(out.rois), dtype=torch.float64, device=c.device)
            if n_fg:
                pred = torch.cat([c[fg], s[fg], y[fg, None]], 1)
                gt = torch.cat([a.center[fg], a.size[fg], a.yaw[fg, None]], 1)
                iou[fg] = paired_iou_3d(pred, gt)
            target = (2 * iou - 0.5).clamp(0, 1).float()
        judged = ~a.ignored
        n_j = max(int(judged.sum()), 1)
        iou_loss = F.binary_cross_entropy_with_logits(out.iou_logit[judged].float(), target[judged], reduction="sum") / n_j
        wb, wh, wd, wi = self.w
        total = wb * box + wh * heading + wd * direction + wi * iou_loss
        return RefineLosses(total, box, heading, direction, iou_loss, n_fg)

"""BEV average precision of square proposals (PAPER.md "Inference and evaluation").

What is compared
----------------
* A proposal's region is its axis-aligned BEV square (``Proposals.bev_boxes``).
* A ground-truth region is, by default (``gt_region="square"``), the axis-aligned square of side
  ``sqrt(w^2 + l^2)`` centred on the box (the region the network is trained to regress); with
  ``gt_region="tight"`` it is the axis-aligned bounding box of the rotated footprint.
* Overlap is the IoU of the two axis-aligned rectangles; a match needs IoU >= ``iou_threshold``
  (0.5).

Matching (per frame and class, as COCO does)
--------------------------------------------
Detections are taken by decreasing score; each takes the still unmatched ground truth of its class,
in its own frame, with the highest IoU >= threshold (a true positive). A detection left unmatched
(including a duplicate of an already matched object) is a false positive, unless one of these
holds, in which case it is dropped from the ranking (it neither rewards nor penalises):

1. its square overlaps an ``IGNORE`` box of the frame (other KITTI types: Truck, Tram, Misc,
   Person_sitting, unknown types) with IoU >= threshold, any number of detections per box. KITTI's
   evaluation likewise ignores detections on "neighbouring" classes (Van for Car, Person_sitting for
   Pedestrian); here Van is already a Car, and every other type is ignored for every class, because
   a class-agnostic proposal on a truck or a tram is not an error a BEV proposal network should be
   charged with. (KITTI would count a Car detection on a Truck as a false positive: this is more
   lenient there.) One ignored box absorbs any number of detections, as a region does.
2. it lies mostly inside a DontCare image region, as in KITTI: the detection's square, raised to a
   cuboid over the fixed height band ``dontcare_z`` (LiDAR z, default -1.7 m to 0 m: the ground
   under a KITTI LiDAR mounted 1.73 m high up to the roof of a car; the proposals carry no height)
   is projected with the frame's ``lidar_to_image``; if the fraction of the projected box's area
   inside some DontCare box is >= ``dontcare_overlap`` (0.5, KITTI: > the class threshold) the
   detection is dropped. A detection with a corner behind the camera (depth <= 0.1 m) is never
   dropped this way. The projected box is not clipped to the image (its size is not known here).

The number of detections dropped each way is counted (``APResult``), never hidden.

Average precision
-----------------
Over all frames, the kept detections of a class by decreasing score give precision and recall
(recall = TP / number of ground truths of the class). The interpolated precision at recall ``r`` is
the highest precision at any recall >= ``r`` (0 if ``r`` is never reached); AP is its mean over the
recall points:

* ``"r40"`` (default): ``1/40, 2/40, ..., 1`` (KITTI's AP|R40);
* ``"r11"``: ``0, 0.1, ..., 1`` (KITTI's original 11 points, PASCAL VOC 2007);
* ``"r101"``: ``0, 0.01, ..., 1`` (COCO, with the points computed exactly as ``numpy.linspace``
  computes them in pycocotools, so that the result equals torchmetrics' ``MeanAveragePrecision`` on
  the same boxes).

A class without ground truth has AP NaN (its precision is undefined) and is left out of the mean;
the mean of no class is NaN. Unlike COCO there is no cap on detections per frame.

States are flat 1-D tensor lists synced with ``cat`` (every rank's and ``merge_state``'s
contributions stay in the same order in every state), with the number of detections and of
ground-truth boxes of each frame, so that after a sync each detection is still matched only inside
its own frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor
from torchmetrics import Metric
from torchmetrics.utilities import dim_zero_cat

from ragno.errors import ConfigError, DataError
from ragno.models.decode import Proposals
from ragno.structures import CLASSES, IGNORE, Boxes

Interpolation = Literal["r40", "r11", "r101"]
GTRegion = Literal["square", "tight"]
#: Corners nearer the camera than this (m) make a projected box meaningless.
MIN_DEPTH = 0.1


def recall_points(interpolation: Interpolation) -> Tensor:
    """Tensor[R], float64: the recall points at which precision is interpolated (module docstring)."""
    if interpolation == "r40":
        return torch.arange(1, 41, dtype=torch.float64) / 40
    if interpolation == "r11":
        return torch.arange(0, 11, dtype=torch.float64) / 10
    if interpolation == "r101":
        # numpy.linspace(0, 1, 101) bit for bit (pycocotools' recThrs): arange * step, last = 1.
        r = torch.arange(0, 101, dtype=torch.float64) * (1.0 / 100)
        r[-1] = 1.0
        return r
    raise ConfigError(f"BEVAveragePrecision option interpolation must be 'r40', 'r11' or 'r101', got {interpolation!r}")


def bev_iou(a: Tensor, b: Tensor) -> Tensor:
    """IoU of axis-aligned rectangles, broadcast over leading dimensions.

    Args:
        a (Tensor[..., N, 4]), b (Tensor[..., M, 4]): (x_min, y_min, x_max, y_max) (m).

    Returns:
        Tensor[..., N, M]: intersection over union (0 where the union is empty).
    """
    a, b = a[..., :, None, :], b[..., None, :, :]
    w = (torch.minimum(a[..., 2], b[..., 2]) - torch.maximum(a[..., 0], b[..., 0])).clamp(min=0)
    h = (torch.minimum(a[..., 3], b[..., 3]) - torch.maximum(a[..., 1], b[..., 1])).clamp(min=0)
    inter = w * h
    union = _area(a) + _area(b) - inter
    return torch.where(union > 0, inter / union.clamp(min=torch.finfo(union.dtype).tiny), torch.zeros_like(inter))


def _area(box: Tensor) -> Tensor:
    return (box[..., 2] - box[..., 0]).clamp(min=0) * (box[..., 3] - box[..., 1]).clamp(min=0)


def gt_regions(boxes: Boxes, region: GTRegion = "square") -> Tensor:
    """Tensor[N, 4]: the BEV regions (x_min, y_min, x_max, y_max) (m) of ground-truth boxes.

    ``"square"``: side ``boxes.diagonal`` = sqrt(w^2 + l^2) centred on the box; ``"tight"``: the
    axis-aligned bounding box of the footprint rotated by ``yaw``.
    """
    if region == "square":
        half = (boxes.diagonal / 2)[:, None].expand(-1, 2)
    elif region == "tight":
        c, s = torch.cos(boxes.yaw).abs(), torch.sin(boxes.yaw).abs()
        hl, hw = boxes.size[:, 0] / 2, boxes.size[:, 1] / 2
        half = torch.stack([c * hl + s * hw, s * hl + c * hw], dim=1)
    else:
        raise ConfigError(f"BEVAveragePrecision option gt_region must be 'square' or 'tight', got {region!r}")
    xy = boxes.center[:, :2]
    return torch.cat([xy - half, xy + half], dim=1)


def projected_boxes(bev: Tensor, lidar_to_image: Tensor, z_range: tuple[float, float]) -> tuple[Tensor, Tensor]:
    """Image boxes of BEV rectangles raised to cuboids over a height band.

    Args:
        bev (Tensor[N, 4]): (x_min, y_min, x_max, y_max), LiDAR frame (m).
        lidar_to_image (Tensor[N, 3, 4]): each rectangle's frame's projection (``structures``).
        z_range: (z_min, z_max) of the cuboids (m).

    Returns:
        box (Tensor[N, 4]): (u1, v1, u2, v2) px, the bounds of the 8 projected corners.
        valid (Tensor[N], bool): every corner lies in front of the camera (depth > ``MIN_DEPTH``).
    """
    x = bev[:, [0, 2]][:, :, None, None].expand(-1, 2, 2, 2)
    y = bev[:, [1, 3]][:, None, :, None].expand(-1, 2, 2, 2)
    z = bev.new_tensor(z_range)[None, None, None, :].expand(bev.shape[0], 2, 2, 2)
    corners = torch.stack([x, y, z], dim=-1).reshape(-1, 8, 3).to(torch.float64)
    P = lidar_to_image.to(torch.float64)
    # geometry.project with one matrix per rectangle.
    h = torch.einsum("nkj,nij->nki", corners, P[:, :, :3]) + P[:, None, :, 3]
    depth = h[..., 2]
    uv = h[..., :2] / depth.clamp(min=MIN_DEPTH)[..., None]
    box = torch.cat([uv.amin(dim=1), uv.amax(dim=1)], dim=1)
    return box.to(bev.dtype), (depth > MIN_DEPTH).all(dim=1)


def inside_fraction(a: Tensor, b: Tensor) -> Tensor:
    """Tensor[..., N, M]: the fraction of each rectangle of ``a`` (Tensor[..., N, 4]) inside each of ``b``."""
    a_, b_ = a[..., :, None, :], b[..., None, :, :]
    w = (torch.minimum(a_[..., 2], b_[..., 2]) - torch.maximum(a_[..., 0], b_[..., 0])).clamp(min=0)
    h = (torch.minimum(a_[..., 3], b_[..., 3]) - torch.maximum(a_[..., 1], b_[..., 1])).clamp(min=0)
    area = _area(a_)
    return torch.where(area > 0, w * h / area.clamp(min=torch.finfo(area.dtype).tiny), torch.zeros_like(area))


def in_dontcare(
    bev: Tensor,
    frame: Tensor,
    lidar_to_image: Tensor,
    dontcare: Sequence[Tensor],
    z_range: tuple[float, float],
    min_fraction: float,
) -> Tensor:
    """Bool Tensor[N]: the detection's projected cuboid lies mostly inside a DontCare region of its frame.

    Args:
        bev (Tensor[N, 4]): detection squares (m). frame (Tensor[N], long): their frame in the batch.
        lidar_to_image (Tensor[B, 3, 4]). dontcare: per frame Tensor[D_b, 4] (u1, v1, u2, v2) px.
        z_range: height band of the cuboid (m). min_fraction: fraction of the projected box's area.
    """
    if bev.shape[0] == 0 or max((len(d) for d in dontcare), default=0) == 0:
        return torch.zeros(bev.shape[0], dtype=torch.bool, device=bev.device)
    regions = torch.nn.utils.rnn.pad_sequence([d.to(bev) for d in dontcare], batch_first=True)  # [B, D, 4]
    real = torch.nn.utils.rnn.pad_sequence(
        [torch.ones(len(d), dtype=torch.bool, device=bev.device) for d in dontcare], batch_first=True
    )
    box, valid = projected_boxes(bev, lidar_to_image[frame], z_range)
    frac = inside_fraction(box[:, None, :], regions[frame])[:, 0]  # [N, D]
    return valid & ((frac >= min_fraction) & real[frame]).any(dim=1)


def _pad_groups(group: Tensor, score: Tensor, num_groups: int) -> tuple[Tensor, Tensor]:
    """Place items into a [G, K] table, each group's row by decreasing score (stable).

    Args:
        group (Tensor[N], long): group of each item in [0, num_groups). score (Tensor[N]).

    Returns:
        index (Tensor[G, K], long): the item in each slot (0 in padding). real (Tensor[G, K], bool).
    """
    order = torch.sort(score, descending=True, stable=True).indices
    order = order[torch.sort(group[order], stable=True).indices]
    counts = torch.bincount(group, minlength=num_groups)
    k = int(counts.max()) if group.numel() else 0
    start = torch.cumsum(counts, 0) - counts
    g = group[order]
    slot = torch.arange(group.numel(), device=group.device) - start[g]
    index = torch.zeros(num_groups, k, dtype=torch.long, device=group.device)
    real = torch.zeros(num_groups, k, dtype=torch.bool, device=group.device)
    index[g, slot] = order
    real[g, slot] = True
    return index, real


def match_greedy(iou: Tensor, det_real: Tensor, gt_real: Tensor, threshold: float) -> Tensor:
    """Greedy matching inside each group, all groups at once.

    Args:
        iou (Tensor[G, K, M]): IoU of each group's detections (by decreasing score) and ground truths.
        det_real (Tensor[G, K], bool), gt_real (Tensor[G, M], bool): which slots are real.
        threshold: minimum IoU of a match.

    Returns:
        Bool Tensor[G, K]: the detection took a ground truth (a true positive). Each detection, in
        rank order, takes the free ground truth with the highest IoU >= threshold.
    """
    G, K, M = iou.shape
    matched = torch.zeros(G, K, dtype=torch.bool, device=iou.device)
    if M == 0:
        return matched
    free = gt_real.clone()
    for r in range(K):  # ranks within a frame (K <= a few tens), every group at once
        best, arg = torch.where(free, iou[:, r], torch.full_like(iou[:, r], -1.0)).max(dim=1)
        hit = (best >= threshold) & det_real[:, r]
        matched[:, r] = hit
        free &= ~(F.one_hot(arg, M).bool() & hit[:, None])
    return matched


def interpolated_ap(tp: Tensor, num_gt: int, points: Tensor) -> Tensor:
    """AP of one ranked list.

    Args:
        tp (Tensor[N], bool): true positive (else false positive), by decreasing score.
        num_gt: ground truths of the class (> 0).
        points (Tensor[R], float64): recall points.

    Returns:
        Tensor[] float64: mean over the points of the highest precision at recall >= the point.
    """
    if tp.numel() == 0:
        return torch.zeros((), dtype=torch.float64, device=tp.device)
    tps = torch.cumsum(tp.to(torch.float64), 0)
    precision = tps / torch.arange(1, tp.numel() + 1, dtype=torch.float64, device=tp.device)
    recall = tps / num_gt
    envelope = precision.flip(0).cummax(0).values.flip(0)
    idx = torch.searchsorted(recall, points.to(recall.device), side="left")
    reached = idx < tp.numel()
    return torch.where(reached, envelope[idx.clamp(max=tp.numel() - 1)], torch.zeros_like(points)).mean()


@dataclass(frozen=True)
class APResult:
    """Per-class AP and the counts behind it (Tensors[C] over ``classes``).

    Attributes:
        classes: class names.
        ap (Tensor[C], float64): average precision in [0, 1], NaN for a class without ground truth.
        num_gt: ground-truth boxes. num_det: detections in total (all kinds below).
        tp, fp: kept detections that matched / did not. ignored: dropped on an ``IGNORE`` box.
        dontcare: dropped inside a DontCare region.
    """

    classes: tuple[str, ...]
    ap: Tensor
    num_gt: Tensor
    num_det: Tensor
    tp: Tensor
    fp: Tensor
    ignored: Tensor
    dontcare: Tensor

    @property
    def mean_ap(self) -> Tensor:
        """Tensor[]: mean AP over the classes that have ground truth (NaN if none has)."""
        has = ~torch.isnan(self.ap)
        return self.ap[has].mean() if bool(has.any()) else torch.tensor(float("nan"), dtype=torch.float64)

    def as_dict(self) -> dict[str, Tensor]:
        """``{"AP/<class>": AP, ..., "mAP": mean}`` (float64 scalars)."""
        out = {f"AP/{name}": self.ap[i] for i, name in enumerate(self.classes)}
        out["mAP"] = self.mean_ap
        return out


def bev_average_precision(
    det_boxes: Tensor,
    det_scores: Tensor,
    det_labels: Tensor,
    det_frame: Tensor,
    gt_boxes: Tensor,
    gt_labels: Tensor,
    gt_frame: Tensor,
    num_frames: int,
    classes: Sequence[str] = CLASSES,
    iou_threshold: float = 0.5,
    interpolation: Interpolation = "r40",
    det_dontcare: Tensor | None = None,
) -> APResult:
    """BEV AP of detections over many frames (module docstring), without a Python loop over boxes.

    Args:
        det_boxes (Tensor[N, 4]): detection regions (x_min, y_min, x_max, y_max) (m).
        det_scores (Tensor[N]); det_labels (Tensor[N], long): class index in [0, C).
        det_frame (Tensor[N], long): frame index in [0, num_frames).
        gt_boxes (Tensor[M, 4]): ground-truth regions (m). gt_labels (Tensor[M], long): class index
            or ``IGNORE``. gt_frame (Tensor[M], long).
        num_frames: F. classes: C names. iou_threshold: minimum IoU of a match.
        interpolation: "r40", "r11" or "r101" (``recall_points``).
        det_dontcare (Tensor[N], bool | None): the detection lies inside a DontCare region.
    """
    C = len(classes)
    device = det_boxes.device
    points = recall_points(interpolation).to(device)
    det_boxes, gt_boxes = det_boxes.to(torch.float64), gt_boxes.to(torch.float64)
    det_labels, gt_labels = det_labels.long(), gt_labels.long()
    det_frame, gt_frame = det_frame.long(), gt_frame.long()
    dc = torch.zeros(len(det_scores), dtype=torch.bool, device=device) if det_dontcare is None else det_dontcare.bool()
    N = det_scores.numel()

    # True positives: groups = (frame, class) pairs that hold detections.
    det_key = det_frame * C + det_labels
    keys, det_group = torch.unique(det_key, return_inverse=True)
    G = keys.numel()
    is_class = gt_labels >= 0
    gt_key = gt_frame[is_class] * C + gt_labels[is_class]
    pos = torch.searchsorted(keys, gt_key).clamp(max=max(G - 1, 0))
    has_det = (keys[pos] == gt_key) if G else torch.zeros_like(gt_key, dtype=torch.bool)
    gt_idx = is_class.nonzero().flatten()[has_det]
    d_index, d_real = _pad_groups(det_group, det_scores, G)
    g_index, g_real = _pad_groups(pos[has_det], torch.zeros(len(gt_idx), device=device), G)
    iou = bev_iou(det_boxes[d_index], gt_boxes[gt_idx[g_index]] if gt_idx.numel() else gt_boxes.new_zeros(G, 0, 4))
    matched_slots = match_greedy(iou, d_real, g_real, iou_threshold)
    tp = torch.zeros(N, dtype=torch.bool, device=device)
    tp[d_index[d_real]] = matched_slots[d_real]

    # Unmatched detections on an IGNORE box of their frame are dropped.
    ignore_idx = (~is_class).nonzero().flatten()
    ignored = torch.zeros(N, dtype=torch.bool, device=device)
    if ignore_idx.numel() and N:
        i_index, i_real = _pad_groups(gt_frame[ignore_idx], torch.zeros(len(ignore_idx), device=device), num_frames)
        regions = gt_boxes[ignore_idx[i_index]][det_frame]  # [N, I, 4]
        over = bev_iou(det_boxes[:, None, :], regions)[:, 0] >= iou_threshold
        ignored = ~tp & (over & i_real[det_frame]).any(dim=1)
    dropped_dc = ~tp & ~ignored & dc
    keep = ~(ignored | dropped_dc)

    ap, counts = [], {k: [] for k in ("num_gt", "num_det", "tp", "fp", "ignored", "dontcare")}
    for c in range(C):  # classes: a handful
        mine = det_labels == c
        num_gt = int((gt_labels == c).sum())
        sel = (mine & keep).nonzero().flatten()
        ranked = sel[torch.sort(det_scores[sel], descending=True, stable=True).indices]
        ap.append(interpolated_ap(tp[ranked], num_gt, points) if num_gt else torch.tensor(float("nan"), dtype=torch.float64, device=device))
        counts["num_gt"].append(num_gt)
        counts["num_det"].append(int(mine.sum()))
        counts["tp"].append(int((mine & tp).sum()))
        counts["fp"].append(int((mine & keep & ~tp).sum()))
        counts["ignored"].append(int((mine & ignored).sum()))
        counts["dontcare"].append(int((mine & dropped_dc).sum()))
    return APResult(
        classes=tuple(classes),
        ap=torch.stack(ap).cpu(),
        **{k: torch.tensor(v, dtype=torch.long) for k, v in counts.items()},
    )


def _concat_proposals(proposals: Sequence[Proposals], device: torch.device) -> Proposals:
    """One ``Proposals`` holding every frame's rows (float32 / long, on ``device``); at least one frame."""

    def cat(parts: list[Tensor], shape: tuple[int, ...], dtype: torch.dtype) -> Tensor:
        return torch.cat([t.reshape(-1, *shape) for t in parts]).to(device, dtype)

    return Proposals(
        center=cat([p.center for p in proposals], (2,), torch.float32),
        side=cat([p.side for p in proposals], (), torch.float32),
        score=cat([p.score for p in proposals], (), torch.float32),
        label=cat([p.label for p in proposals], (), torch.long),
    )


def _concat_boxes(boxes: Sequence[Boxes], device: torch.device) -> Boxes:
    """One ``Boxes`` with every frame's centre, size, yaw and label (other fields neutral); at least one frame."""
    fields = ("center", "size", "yaw", "label")
    return Boxes.create(*(torch.cat([getattr(b, f) for b in boxes]).to(device) for f in fields))


class BEVAveragePrecision(Metric):
    """BEV AP per class and mAP of square proposals, as a torchmetrics ``Metric`` (module docstring).

    Args:
        classes: class names, in label order (default Car, Pedestrian, Cyclist).
        iou_threshold: minimum BEV IoU of a match (0.5).
        interpolation: "r40" (KITTI R40, default), "r11" or "r101" (COCO).
        gt_region: "square" (side sqrt(w^2 + l^2), default) or "tight" (bounding box of the footprint).
        dontcare_z: (z_min, z_max) LiDAR height band (m) of the cuboid projected for the DontCare test.
        dontcare_overlap: fraction of the projected box inside a DontCare region that drops it.

    ``compute()`` returns ``{"AP/<class>": ..., "mAP": ...}`` (float64 scalars, AP in [0, 1]);
    ``compute_result()`` the ``APResult`` with the counts.
    """

    is_differentiable = False
    higher_is_better = True
    full_state_update = False

    # Every state is a list of 1-D tensors (boxes flattened) so that the empty placeholder torchmetrics
    # gives a rank without data concatenates with the others.
    det_boxes: list[Tensor]
    det_scores: list[Tensor]
    det_labels: list[Tensor]
    det_dontcare: list[Tensor]
    gt_boxes: list[Tensor]
    gt_labels: list[Tensor]
    frame_num_det: list[Tensor]
    frame_num_gt: list[Tensor]

    def __init__(
        self,
        classes: Sequence[str] = CLASSES,
        iou_threshold: float = 0.5,
        interpolation: Interpolation = "r40",
        gt_region: GTRegion = "square",
        dontcare_z: tuple[float, float] = (-1.7, 0.0),
        dontcare_overlap: float = 0.5,
        **kwargs: Any,
    ) -> None:
        super().__init__(**kwargs)
        if not 0 < iou_threshold <= 1:
            raise ConfigError(f"BEVAveragePrecision option iou_threshold must be in (0, 1], got {iou_threshold}")
        if not 0 < dontcare_overlap <= 1:
            raise ConfigError(f"BEVAveragePrecision option dontcare_overlap must be in (0, 1], got {dontcare_overlap}")
        if len(dontcare_z) != 2 or not dontcare_z[0] < dontcare_z[1]:
            raise ConfigError(f"BEVAveragePrecision option dontcare_z must be (z_min, z_max) increasing, got {dontcare_z}")
        if len(classes) == 0:
            raise ConfigError("BEVAveragePrecision option classes must name at least one class")
        recall_points(interpolation)  # validates
        gt_regions(Boxes.empty(), gt_region)  # validates
        self.classes = tuple(classes)
        self.iou_threshold = float(iou_threshold)
        self.interpolation: Interpolation = interpolation
        self.gt_region: GTRegion = gt_region
        self.dontcare_z = (float(dontcare_z[0]), float(dontcare_z[1]))
        self.dontcare_overlap = float(dontcare_overlap)
        for name in ("det_boxes", "det_scores", "det_labels", "det_dontcare", "gt_boxes", "gt_labels",
                     "frame_num_det", "frame_num_gt"):
            self.add_state(name, default=[], dist_reduce_fx="cat")

    def update(
        self,
        proposals: Sequence[Proposals],
        targets: Sequence[Boxes],
        dontcare: Sequence[Tensor] | None = None,
        lidar_to_image: Tensor | None = None,
    ) -> None:
        """Add a batch of frames.

        Args:
            proposals: per frame, the detections (``Proposals``; label = class index in [0, C)).
            targets: per frame, the ground truth (``Boxes``, LiDAR frame; label = class index or
                ``IGNORE``).
            dontcare: per frame, DontCare image regions Tensor[D, 4] (u1, v1, u2, v2) px, or None.
            lidar_to_image (Tensor[B, 3, 4]): per frame projection; needed when a DontCare region
                is given.
        """
        B = len(proposals)
        if len(targets) != B:
            raise DataError(f"BEVAveragePrecision.update: {B} frames of proposals but {len(targets)} of targets")
        if dontcare is not None and len(dontcare) != B:
            raise DataError(f"BEVAveragePrecision.update: {B} frames of proposals but {len(dontcare)} of dontcare")
        if B == 0:
            return
        C = len(self.classes)
        dev = self.device
        # One Proposals / Boxes for the whole batch, so that regions are computed once.
        det = _concat_proposals(proposals, dev)
        boxes, scores, labels = det.bev_boxes, det.score, det.label
        num_det = torch.tensor([len(p) for p in proposals], dtype=torch.long, device=dev)
        if labels.numel() and (int(labels.min()) < 0 or int(labels.max()) >= C):
            raise DataError(f"BEVAveragePrecision.update: proposal labels must be in [0, {C}), got {labels.unique().tolist()}")
        if not bool(torch.isfinite(boxes).all() & torch.isfinite(scores).all()):
            raise DataError("BEVAveragePrecision.update: proposals with non-finite centre, side or score")
        gt = _concat_boxes(targets, dev)
        gt_boxes, gt_labels = gt_regions(gt, self.gt_region), gt.label
        if gt_labels.numel() and (int(gt_labels.min()) < IGNORE or int(gt_labels.max()) >= C):
            raise DataError(
                f"BEVAveragePrecision.update: target labels must be in [0, {C}) or IGNORE ({IGNORE}), "
                f"got {gt_labels.unique().tolist()}"
            )
        if not bool(torch.isfinite(gt_boxes).all()):
            raise DataError("BEVAveragePrecision.update: targets with non-finite centre, size or yaw")
        dc = torch.zeros(len(scores), dtype=torch.bool, device=dev)
        if dontcare is not None and any(len(d) for d in dontcare):
            if lidar_to_image is None or tuple(lidar_to_image.shape) != (B, 3, 4):
                got = None if lidar_to_image is None else tuple(lidar_to_image.shape)
                raise DataError(f"BEVAveragePrecision.update: DontCare regions need lidar_to_image [{B}, 3, 4], got {got}")
            frame = torch.repeat_interleave(torch.arange(B, device=dev), num_det)
            regions = [d.reshape(-1, 4).to(dev, torch.float32) for d in dontcare]
            dc = in_dontcare(boxes, frame, lidar_to_image.to(dev), regions, self.dontcare_z, self.dontcare_overlap)
        self.det_boxes.append(boxes.reshape(-1))
        self.det_scores.append(scores)
        self.det_labels.append(labels)
        self.det_dontcare.append(dc.to(torch.long))
        self.gt_boxes.append(gt_boxes.reshape(-1))
        self.gt_labels.append(gt_labels)
        self.frame_num_det.append(num_det)
        self.frame_num_gt.append(torch.tensor([len(t) for t in targets], dtype=torch.long, device=dev))

    def _evaluate(self) -> APResult:
        def cat(state: list[Tensor] | Tensor) -> Tensor:
            if isinstance(state, Tensor):
                return state
            return dim_zero_cat(state) if len(state) else torch.zeros(0, device=self.device)

        num_det, num_gt = cat(self.frame_num_det).long(), cat(self.frame_num_gt).long()
        frames = torch.arange(num_det.numel(), device=num_det.device)
        return bev_average_precision(
            det_boxes=cat(self.det_boxes).reshape(-1, 4),
            det_scores=cat(self.det_scores),
            det_labels=cat(self.det_labels).long(),
            det_frame=torch.repeat_interleave(frames, num_det),
            gt_boxes=cat(self.gt_boxes).reshape(-1, 4),
            gt_labels=cat(self.gt_labels).long(),
            gt_frame=torch.repeat_interleave(frames, num_gt),
            num_frames=num_det.numel(),
            classes=self.classes,
            iou_threshold=self.iou_threshold,
            interpolation=self.interpolation,
            det_dontcare=cat(self.det_dontcare).bool(),
        )

    def compute(self) -> dict[str, Tensor]:
        """``{"AP/<class>": AP, ..., "mAP": mean over classes with ground truth}``, float64 scalars."""
        return self._evaluate().as_dict()

    def compute_result(self) -> APResult:
        """The full ``APResult`` (AP and counts), over all ranks' frames."""
        with self.sync_context():
            return self._evaluate()

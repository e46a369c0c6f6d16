"""What a trained heatmap network gets right and wrong, object by object (``ragno diagnose``).

For every class box centred on the grid of a split (usually the training frames: a network that
cannot fit them has a defect), from the network's raw output on the unaugmented frame:

* peak: whether one of the sample's top-K proposals (3x3 local maxima of the heatmaps) of the
  object's own class lies within ``near`` output cells (Chebyshev) of the object's cell, how far
  the nearest one is, its rank, and the own-class score at the object's cell; whether the best
  proposal near the object is of another class (a wrong-class peak);
* regression at the object's cell (its positive cell): the errors of dx, dy (m) and of the side s
  (m, signed: + = too large; and relative to the true side);
* recall: whether a same-class proposal of the top K has BEV IoU >= 0.5 with the object's square;
* the FPN heads' merge: the share of each scale (out16, out8, out4) at the object's cell of its
  class channel: the softmax weights for ``merge=softmax``, which scale wins for ``merge=max``;
* the LiDAR points inside the object's 3D box (of the sample as evaluated): ``breakdown`` gives the
  recall and the own-class peaks by point count and by range, which tells objects the sensor barely
  saw from objects the network misses (on the real nuScenes scene a third of the cars hold no point).

``ObjectRecord`` holds one object; ``summarise`` reduces them per class. Everything is computed on
tensors of the batch; there is no loop over points, voxels or cells, only over the samples of a batch.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Iterable, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from ragno.data.grid import BEVGrid
from ragno.geometry import points_in_boxes
from ragno.evaluation.metrics import bev_iou, gt_regions
from ragno.models.decode import Proposals
from ragno.structures import IGNORE, Batch

#: Scale names of the FPN heads' inputs, coarse to fine.
SCALES = ("out16", "out8", "out4")


@dataclass(frozen=True)
class ObjectRecord:
    """One ground-truth object against the network's output (see the module docstring)."""

    frame: str
    label: int
    side: float                  # true square side sqrt(w^2 + l^2) (m)
    range_m: float               # distance of the centre from the sensor in BEV (m)
    score: float                 # own-class heatmap score at the object's cell
    peak: bool                   # an own-class proposal (a top-K local maximum) within ``near`` cells
    peak_offset: float           # Chebyshev distance (cells) to the nearest own-class proposal (inf: none)
    rank: int                    # rank (0 = best) of the nearest own-class proposal within ``near`` cells; -1: none in the top K
    wrong_class: bool            # the best proposal within ``near`` cells is of another class
    err_dx: float                # predicted - target at the object's cell (m)
    err_dy: float
    err_s: float
    found: bool                  # a same-class top-K proposal with IoU >= iou
    best_iou: float              # best IoU of a same-class top-K proposal
    merge_weights: tuple[float, ...]  # share of each scale at the object's cell (sums to 1)
    points: int = -1             # LiDAR points inside the object's 3D box (-1: not counted)


def merge_shares(stack: Tensor, op: str) -> Tensor:
    """Share of each scale in the merged value: Tensor[S, ...] -> Tensor[S, ...] summing to 1 over S.

    ``softmax``: the merge's own weights; ``max``: 1 for the scale that wins (ties split evenly);
    anything else: uniform.
    """
    if op == "softmax":
        return F.softmax(stack.float(), dim=0)
    if op == "max":
        win = (stack == stack.amax(dim=0, keepdim=True)).float()
        return win / win.sum(dim=0, keepdim=True)
    return torch.full_like(stack.float(), 1.0 / stack.shape[0])


def _sample_records(
    frame: str,
    heatmap: Tensor,
    regression: Tensor,
    shares: Tensor | None,
    boxes: Any,
    props: Proposals,
    grid: BEVGrid,
    near: int,
    iou: float,
    points: Tensor | None = None,
) -> list[ObjectRecord]:
    """Records of one sample: heatmap logits [C, H, W], regression [3, H, W], shares [S, C, H, W] | None,
    points (Tensor[P, >=3] | None): the sample's points, counted inside each box."""
    keep = (boxes.label != IGNORE) & grid.inside(boxes.center[:, :2])
    label = boxes.label[keep]
    if label.numel() == 0:
        return []
    center = boxes.center[keep]
    side = torch.hypot(boxes.size[keep, 0], boxes.size[keep, 1])
    C, H, W = heatmap.shape
    ix, iy = grid.cell_index(center[:, :2], out=True)
    ix, iy = ix.clamp(0, H - 1), iy.clamp(0, W - 1)
    scores = torch.sigmoid(heatmap.float())

    # Proposals within `near` cells of each object: own class (rank) and any class (wrong class).
    n = label.numel()
    if len(props):
        pix, piy = grid.cell_index(props.center, out=True)
        pd = torch.maximum((pix[None, :] - ix[:, None]).abs(), (piy[None, :] - iy[:, None]).abs())  # [N, P]
        close = pd <= near
        same = props.label[None, :] == label[:, None]
        order = torch.arange(len(props))[None, :].expand(n, -1)
        big = len(props) + 1
        own_rank = torch.where(close & same, order, torch.full_like(order, big)).amin(dim=1)
        dist = torch.where(same, pd.float(), torch.full_like(pd, float("inf"), dtype=torch.float32)).amin(dim=1)
        any_rank = torch.where(close, order, torch.full_like(order, big)).amin(dim=1)
        wrong = (any_rank < big) & (any_rank < own_rank)
        ious = bev_iou(gt_regions(boxes.select(keep)), props.bev_boxes)  # [N, P]
        ious = torch.where(same, ious, torch.zeros_like(ious))
        best_iou = ious.amax(dim=1)
        rank = torch.where(own_rank < big, own_rank, torch.full_like(own_rank, -1))
    else:
        wrong = torch.zeros(n, dtype=torch.bool)
        best_iou = torch.zeros(n)
        rank = torch.full((n,), -1, dtype=torch.long)
        dist = torch.full((n,), float("inf"))

    # This object's own (dx, dy, s) (the target map holds one object per shared cell).
    xc, yc = grid.cell_center(ix, iy, out=True)
    own = torch.stack([xc - center[:, 0], yc - center[:, 1], side])
    err = regression[:, ix, iy].float() - own
    score = scores[label, ix, iy]
    w = shares[:, label, ix, iy].T if shares is not None else torch.ones(n, 1)  # [N, S]
    rng = torch.hypot(center[:, 0], center[:, 1])
    counts = (points_in_boxes(points, center, boxes.size[keep], boxes.yaw[keep]).sum(dim=1)
              if points is not None else torch.full((n,), -1))
    return [
        ObjectRecord(
            frame=frame,
            label=int(label[k]),
            side=float(side[k]),
            range_m=float(rng[k]),
            score=float(score[k]),
            peak=bool(dist[k] <= near),
            peak_offset=float(dist[k]),
            rank=int(rank[k]),
            wrong_class=bool(wrong[k]),
            err_dx=float(err[0, k]),
            err_dy=float(err[1, k]),
            err_s=float(err[2, k]),
            found=bool(best_iou[k] >= iou),
            best_iou=float(best_iou[k]),
            merge_weights=tuple(float(v) for v in w[k]),
            points=int(counts[k]),
        )
        for k in range(n)
    ]


def object_records(
    model: Any,
    batch: Batch,
    props: Sequence[Proposals],
    grid: BEVGrid,
    near: int = 1,
    iou: float = 0.5,
    points: Sequence[Tensor] | None = None,
) -> list[ObjectRecord]:
    """Records of every class object of ``batch`` (on the CPU) for a heatmap network ``model``
    (``RAGNORPN``: ``pyramid``, ``heads``, ``cls_head``); ``props`` its decoded proposals; ``points``
    each sample's points (Tensor[P, >=3]), to count those inside each object's box."""
    with torch.no_grad():
        pyramid = model.pyramid(batch)
        cls_scales = torch.stack(model.cls_head.scales(pyramid))  # [S, B, C, H, W]
        heatmap = model.cls_head.merge.fn(cls_scales)
        regression = model.heads(pyramid).regression
        shares = merge_shares(cls_scales, getattr(model.cls_head.merge, "name", ""))
    boxes = batch.to("cpu").boxes
    out: list[ObjectRecord] = []
    for b in range(batch.size):
        out += _sample_records(
            batch.infos[b].frame_id, heatmap[b].cpu(), regression[b].cpu(), shares[:, b].cpu(),
            boxes[b], props[b], grid, near, iou, None if points is None else points[b].cpu(),
        )
    return out


#: Bins of ``breakdown``: LiDAR points inside the box, and range (m); each a half-open [lo, hi).
POINT_BINS = ((0, 1), (1, 5), (5, 20), (20, None))
RANGE_BINS = ((0.0, 20.0), (20.0, 35.0), (35.0, None))


def _bin_name(lo: float, hi: float | None, unit: str) -> str:
    if hi is None:
        return f">= {lo:g}{unit}"
    return f"{lo:g}{unit}" if hi == lo + 1 and not unit else f"{lo:g}-{hi:g}{unit}" if unit else f"{lo:g}-{hi - 1:g}"


def breakdown(records: Iterable[ObjectRecord], classes: Sequence[str]) -> list[dict[str, Any]]:
    """Recall (found at the IoU) and own-class peaks per class by LiDAR points in the box (``POINT_BINS``;
    records with counted points only) and by range (``RANGE_BINS``): rows {"class", "by", "bin", "objects",
    "found", "peak", "score_median"}."""
    records = list(records)
    rows = []
    for i, c in enumerate(classes):
        rs = [r for r in records if r.label == i]
        if not rs:
            continue
        for by, bins, value, unit in (("points", POINT_BINS, lambda r: r.points, ""), ("range", RANGE_BINS, lambda r: r.range_m, " m")):
            for lo, hi in bins:
                sel = [r for r in rs if (by != "points" or r.points >= 0) and value(r) >= lo and (hi is None or value(r) < hi)]
                if not sel:
                    continue
                rows.append({"class": c, "by": by, "bin": _bin_name(lo, hi, unit), "objects": len(sel),
                             "found": sum(r.found for r in sel) / len(sel), "peak": sum(r.peak for r in sel) / len(sel),
                             "score_median": _median(torch.tensor([r.score for r in sel]))})
    return rows


def _median(values: Tensor) -> float:
    return float(values.median()) if values.numel() else float("nan")


def summarise(records: Iterable[ObjectRecord], classes: Sequence[str]) -> dict[str, dict[str, float]]:
    """Per class (and "all"): objects, share with an own-class peak, found at IoU 0.5 (recall of the
    top K), wrong-class peaks, median |dx|, |dy| (m), median signed and relative s error, median
    score, mean merge share per scale."""
    records = list(records)
    out: dict[str, dict[str, float]] = {}
    groups = [(c, [r for r in records if r.label == i]) for i, c in enumerate(classes)] + [("all", records)]
    for name, rs in groups:
        n = len(rs)
        if n == 0:
            out[name] = {"objects": 0}
            continue
        t = lambda f: torch.tensor([float(getattr(r, f)) for r in rs])  # noqa: E731
        side = t("side")
        w = torch.tensor([r.merge_weights for r in rs]).mean(dim=0)
        entry = {
            "objects": n,
            "peak": float(t("peak").mean()),
            "found": float(t("found").mean()),
            "wrong_class": float(t("wrong_class").mean()),
            "score_median": _median(t("score")),
            "dx_abs_median": _median(t("err_dx").abs()),
            "dy_abs_median": _median(t("err_dy").abs()),
            "s_err_median": _median(t("err_s")),
            "s_rel_err_median": _median(t("err_s") / side),
        }
        if w.numel() == len(SCALES):
            entry.update({f"merge_{s}": float(v) for s, v in zip(SCALES, w)})
        out[name] = entry
    return out


def records_as_dicts(records: Iterable[ObjectRecord]) -> list[dict[str, Any]]:
    return [asdict(r) for r in records]

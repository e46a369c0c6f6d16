"""nuScenes' detection measure of oriented boxes: AP by centre distance and the true-positive errors.

The official nuScenes detection benchmark (nuscenes-devkit, ``nuscenes/eval/detection``: ``accumulate``,
``calc_ap``, ``calc_tp``) does not match boxes by IoU: a detection is a true positive of a ground truth
of its class whose BEV centre lies closer than a distance threshold. This module computes it for a
second stage's boxes (``refine=``) on the samples ``ragno eval`` scores, with the devkit's constants:

* **Matching** (per class and threshold ``d`` in ``DIST_THS`` = 0.5, 1, 2, 4 m): the detections of all
  frames in order of decreasing score; each takes the closest not yet taken ground truth of its class
  in its frame (BEV centre distance), and is a true positive when that distance is ``< d``, else a
  false positive. Frames do not interact, so the matching runs over all frames at once, one detection
  rank at a time (a loop over at most ``top_k`` ranks, vectorised over frames and boxes).
* **AP**: precision ``TP / (TP + FP)`` and recall ``TP / N`` along that order, interpolated (numpy's
  ``interp``, zero beyond the last recall, no monotone envelope: the devkit's) at 101 recalls in
  [0, 1]; the points of recall ``<= MIN_RECALL`` (0.1) are dropped and ``MIN_PRECISION`` (0.1)
  subtracted: ``AP = mean(max(p - 0.1, 0)) / 0.9``. The class's AP is its mean over the four
  thresholds, mAP the mean over classes.
* **True-positive errors** (the matches at ``TP_DIST_TH`` = 2 m): ATE the BEV centre distance (m), ASE
  ``1 - IoU`` of the two boxes aligned (same centre and heading: sizes only), AOE the smallest yaw
  difference (rad, period 2 pi). Each is the running mean along the score order, interpolated at the
  same 101 recalls through the confidences as the devkit does, and averaged from recall 0.1 to the
  highest recall reached; a class that never reaches recall 0.1 has error 1 (the devkit's value).

Where ragno differs, and why
----------------------------
* The ground truth is what ``ragno eval``'s own measure scores: the sample's boxes in the search space
  (the reader's ``data.min_lidar_points`` filter in place of the devkit's "at least one LiDAR or radar
  point" and class ranges). A class without ground truth has AP NaN and stays out of the mean
  (the devkit scores it 0), as everywhere in ragno.
* ``IGNORE`` boxes (e.g. bicycles that cannot be told ridden or parked, nuscenes.py): a detection not
  matched to a box of its class whose centre is within the threshold of an ``IGNORE`` box is neither a
  true nor a false positive (as the devkit drops the detections inside bicycle racks); they are
  counted (``NuScenesDetResult.ignored``).
* No NDS: the nuScenes detection score also needs velocity and attribute errors, which a region
  proposal network on single sweeps does not predict; mAP, mATE, mASE and mAOE are reported.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
from torch import Tensor

from ragno.structures import IGNORE, Boxes

DIST_THS: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)
TP_DIST_TH = 2.0
MIN_RECALL = 0.1
MIN_PRECISION = 0.1
TP_ERRORS: tuple[str, ...] = ("ATE", "ASE", "AOE")
_RECALLS = np.linspace(0.0, 1.0, 101)


@dataclass(frozen=True)
class FrameBoxes:
    """Oriented boxes of one frame: ``box`` [N, 7] (x, y, z, l, w, h, yaw; LiDAR frame, yaw the heading),
    ``label`` [N] (class index or ``IGNORE``), ``score`` [N] (detections; ones for ground truth)."""

    box: Tensor
    label: Tensor
    score: Tensor

    def __post_init__(self) -> None:
        n = self.box.shape[0]
        if self.box.shape != (n, 7) or self.label.shape != (n,) or self.score.shape != (n,):
            raise ValueError(f"FrameBoxes: box {tuple(self.box.shape)}, label {tuple(self.label.shape)}, "
                             f"score {tuple(self.score.shape)} do not describe N boxes")  # fmt: skip

    @classmethod
    def of_boxes(cls, b: Boxes) -> FrameBoxes:
        """Ground truth from a sample's ``Boxes``."""
        box = torch.cat([b.center, b.size, b.yaw[:, None]], 1).double().cpu()
        return cls(box, b.label.long().cpu(), torch.ones(len(box), dtype=torch.float64))

    @classmethod
    def of_detections(cls, box: Tensor, label: Tensor, score: Tensor) -> FrameBoxes:
        """Detections (e.g. a refined ``Proposals``' ``box``, ``label`` and ``score``)."""
        return cls(box.double().cpu(), label.long().cpu(), score.double().cpu())


@dataclass(frozen=True)
class NuScenesDetResult:
    """``ap`` [C, T] (fractions; NaN without ground truth), ``errors`` [C, 3] (ATE m, ASE, AOE rad in
    ``TP_ERRORS`` order; NaN without ground truth), ``num_gt`` / ``num_det`` / ``ignored`` [C]."""

    classes: tuple[str, ...]
    dist_ths: tuple[float, ...]
    ap: Tensor
    errors: Tensor
    num_gt: Tensor
    num_det: Tensor
    ignored: Tensor

    @property
    def class_ap(self) -> Tensor:
        """[C]: each class's AP, the mean over the distance thresholds."""
        return self.ap.mean(1)

    @property
    def mAP(self) -> float:
        """The mean of ``class_ap`` over the classes with ground truth (NaN if none)."""
        return _nanmean(self.class_ap)

    def mean_error(self, name: str) -> float:
        """mATE / mASE / mAOE: the mean of one error over the classes with ground truth."""
        return _nanmean(self.errors[:, TP_ERRORS.index(name)])


def _nanmean(v: Tensor) -> float:
    v = v[~torch.isnan(v)]
    return float(v.mean()) if v.numel() else math.nan


def _pad(frames: Sequence[FrameBoxes], keep: list[Tensor]) -> tuple[Tensor, Tensor, Tensor]:
    """The kept boxes of every frame padded to [F, K, 7], their scores [F, K] and validity [F, K]."""
    k = max([int(m.sum()) for m in keep] + [1])
    box = torch.zeros(len(frames), k, 7, dtype=torch.float64)
    score = torch.full((len(frames), k), -math.inf, dtype=torch.float64)
    valid = torch.zeros(len(frames), k, dtype=torch.bool)
    for i, (f, m) in enumerate(zip(frames, keep)):  # frames, not boxes: one copy each
        n = int(m.sum())
        box[i, :n], score[i, :n], valid[i, :n] = f.box[m], f.score[m], True
    return box, score, valid


def _greedy(det: Tensor, det_valid: Tensor, gt: Tensor, gt_valid: Tensor, th: float) -> Tensor:
    """Per frame, detections in rank order take the closest free ground truth: [F, D] the matched
    index (-1 when none is closer than ``th``)."""
    dist = torch.cdist(det[..., :2], gt[..., :2])  # [F, D, G]
    free = gt_valid.clone()
    match = torch.full(det.shape[:2], -1, dtype=torch.long)
    rows = torch.arange(det.shape[0])
    for r in range(det.shape[1]):  # detection ranks (<= top_k), vectorised over frames
        d = torch.where(free, dist[:, r], math.inf)
        best, j = d.min(1)
        hit = det_valid[:, r] & (best < th)
        match[hit, r] = j[hit]
        free[rows[hit], j[hit]] = False
    return match


def _aligned_iou(a: Tensor, b: Tensor) -> Tensor:
    """IoU of boxes [N, 3] sizes put on the same centre and heading (the devkit's ``scale_iou``)."""
    inter = torch.minimum(a, b).prod(1)
    return inter / (a.prod(1) + b.prod(1) - inter)


def _yaw_diff(a: Tensor, b: Tensor) -> Tensor:
    """Smallest absolute difference of two headings (rad, period 2 pi)."""
    d = torch.remainder(a - b + math.pi, 2 * math.pi) - math.pi
    return d.abs()


def _curve(score: Tensor, tp: Tensor, npos: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Score order, and the precision and confidence at the 101 recalls (the devkit's ``accumulate``)."""
    order = torch.argsort(score, descending=True, stable=True)
    tps = tp[order].double().cumsum(0).numpy()
    fps = (~tp[order]).double().cumsum(0).numpy()
    conf = score[order].numpy()
    prec = tps / (tps + fps)
    rec = tps / npos
    return order.numpy(), np.interp(_RECALLS, rec, prec, right=0), np.interp(_RECALLS, rec, conf, right=0)


def _ap(prec: np.ndarray) -> float:
    p = prec[round(100 * MIN_RECALL) + 1 :] - MIN_PRECISION
    return float(np.clip(p, 0, None).mean()) / (1.0 - MIN_PRECISION)


def _tp_error(err: np.ndarray, err_conf: np.ndarray, conf: np.ndarray) -> float:
    """One true-positive error along the recalls (``accumulate``'s cummean and interpolation, ``calc_tp``)."""
    first = round(100 * MIN_RECALL) + 1
    nonzero = np.nonzero(conf)[0]
    last = int(nonzero[-1]) if len(nonzero) else 0
    if last < first or not len(err):
        return 1.0
    running = np.cumsum(err) / np.arange(1, len(err) + 1)
    at = np.interp(conf[::-1], err_conf[::-1], running[::-1])[::-1]
    return float(np.mean(at[first : last + 1]))


def nuscenes_ap(
    gt: Sequence[FrameBoxes],
    det: Sequence[FrameBoxes],
    classes: Sequence[str],
    dist_ths: Sequence[float] = DIST_THS,
) -> NuScenesDetResult:
    """nuScenes' detection AP per class and distance threshold, and the true-positive errors (module docstring).

    Raises:
        ValueError: different numbers of frames, or a detection score that is not finite.
    """
    if len(gt) != len(det):
        raise ValueError(f"gt has {len(gt)} frames, det {len(det)}")
    if any(len(d.score) and not bool(torch.isfinite(d.score).all()) for d in det):
        raise ValueError("detection scores must be finite")
    classes, dist_ths = tuple(classes), tuple(float(t) for t in dist_ths)
    C, T = len(classes), len(dist_ths)
    ap = torch.full((C, T), math.nan, dtype=torch.float64)
    errors = torch.full((C, len(TP_ERRORS)), math.nan, dtype=torch.float64)
    num_gt = torch.zeros(C, dtype=torch.long)
    num_det = torch.zeros(C, dtype=torch.long)
    ignored = torch.zeros(C, dtype=torch.long)
    ig_box, _, ig_valid = _pad(gt, [g.label == IGNORE for g in gt])
    for c in range(C):  # classes x thresholds: 12 turns
        g_box, _, g_valid = _pad(gt, [g.label == c for g in gt])
        # each frame's detections of the class by decreasing score (the rank order of the matching)
        d_keep = [d.label == c for d in det]
        d_sorted = [FrameBoxes(d.box[m], d.label[m], d.score[m]) for d, m in zip(det, d_keep)]
        d_sorted = [FrameBoxes(f.box[o], f.label[o], f.score[o])
                    for f in d_sorted for o in [torch.argsort(f.score, descending=True, stable=True)]]  # fmt: skip
        d_box, d_score, d_valid = _pad(d_sorted, [torch.ones(len(f.score), dtype=torch.bool) for f in d_sorted])
        npos, ndet = int(g_valid.sum()), int(d_valid.sum())
        num_gt[c], num_det[c] = npos, ndet
        if npos == 0:
            continue
        near_ignore = torch.where(ig_valid[:, None, :], torch.cdist(d_box[..., :2], ig_box[..., :2]), math.inf).amin(2)
        for t, th in enumerate(dist_ths):
            match = _greedy(d_box, d_valid, g_box, g_valid, th)
            tp = match >= 0
            drop = ~tp & (near_ignore < th)
            scored = d_valid & ~drop
            if th == TP_DIST_TH:
                ignored[c] = int((d_valid & drop).sum())
            if not bool(scored.any()):
                ap[c, t] = 0.0
                if th == TP_DIST_TH:
                    errors[c] = 1.0
                continue
            order, prec, conf = _curve(d_score[scored], tp[scored], npos)
            ap[c, t] = _ap(prec)
            if th == TP_DIST_TH:
                f, r = torch.nonzero(scored, as_tuple=True)
                f, r = f[torch.from_numpy(order)], r[torch.from_numpy(order)]
                hit = tp[f, r]
                f, r = f[hit], r[hit]
                pb, gb = d_box[f, r], g_box[f, match[f, r]]
                err = torch.stack([
                    torch.linalg.norm(pb[:, :2] - gb[:, :2], dim=1), 1 - _aligned_iou(pb[:, 3:6], gb[:, 3:6]),
                    _yaw_diff(pb[:, 6], gb[:, 6]),
                ], 1).numpy()  # fmt: skip
                err_conf = d_score[f, r].numpy()
                errors[c] = torch.tensor([_tp_error(err[:, k], err_conf, conf) for k in range(len(TP_ERRORS))])
    return NuScenesDetResult(classes, dist_ths, ap, errors, num_gt, num_det, ignored)

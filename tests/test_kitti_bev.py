"""KITTI BEV AP: rotated IoU against hand values and shapely, the vectorised devkit against a plain
loop reference of the devkit, and hand cases whose AP follows from the devkit's threshold rule."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
import torch

from ragno.data.kitti import KittiObject
from ragno.evaluation.kitti_bev import (
    DIFFICULTIES,
    KittiBEVResult,
    KittiFrameObjects,
    get_thresholds,
    iou_3d,
    kitti_bev_ap,
    paired_iou_3d,
    paired_rotated_bev_intersection,
    paired_rotated_bev_iou,
    rotated_bev_iou,
)


def box(*rows: tuple[float, float, float, float, float]) -> torch.Tensor:
    return torch.tensor(rows, dtype=torch.float64).reshape(-1, 5)


def iou1(a: tuple, b: tuple) -> float:
    return float(rotated_bev_iou(box(a), box(b))[0, 0])


# ----------------------------------------------------------------------------------------------
# Rotated IoU
# ----------------------------------------------------------------------------------------------


def test_iou_hand_cases():
    assert iou1((0, 0, 1, 1, 0), (0.5, 0, 1, 1, 0)) == pytest.approx(1 / 3, abs=1e-12)
    assert iou1((0, 0, 1, 1, 0), (0, 0.5, 1, 1, 0)) == pytest.approx(1 / 3, abs=1e-12)
    s = 2.0  # a square and itself turned 45 degrees: a regular octagon of inradius s/2
    octagon = 8 * (s / 2) ** 2 * math.tan(math.pi / 8)
    assert octagon == pytest.approx(2 * (math.sqrt(2) - 1) * s**2)
    assert iou1((1, 2, s, s, 0.3), (1, 2, s, s, 0.3 + math.pi / 4)) == pytest.approx(octagon / (2 * s**2 - octagon), abs=1e-12)
    assert iou1((0, 0, 2, 1, 0.4), (5, 0, 2, 1, 0.4)) == 0.0  # disjoint
    assert iou1((0, 0, 4, 3, 0.7), (0.2, -0.1, 1, 0.5, 2.0)) == pytest.approx(0.5 / 12, abs=1e-12)  # inside
    assert iou1((3, -1, 4, 2, 1.1), (3, -1, 4, 2, 1.1)) == pytest.approx(1.0, abs=1e-12)
    other = (0.7, 0.3, 3, 1, -0.4)
    assert iou1((0, 0, 4, 2, 0.5), other) == pytest.approx(iou1((0, 0, 4, 2, 0.5 + math.pi), other), abs=1e-12)
    assert iou1((0, 0, 4, 2, 0), (2, 0, 4, 2, 0)) == pytest.approx(1 / 3, abs=1e-12)
    assert iou1((0, 0, 4, 2, 0), (4, 0, 4, 2, 0)) == pytest.approx(0.0, abs=1e-12)  # touching


def test_iou_zero_size_and_shapes():
    a = box((0, 0, 0, 0, 0), (0, 0, 2, 0, 0.3), (0, 0, 2, 2, 0), (0, 0, 0, 0, 0))
    b = box((0, 0, 0, 0, 0), (0, 0, 2, 2, 0), (0, 0, 0, 3, 0.1), (1, 1, 2, 2, 0))
    out = paired_rotated_bev_iou(a, b)
    assert out.dtype == torch.float64 and not out.isnan().any()
    assert out.tolist() == [0.0, 0.0, 0.0, 0.0]
    assert rotated_bev_iou(box(), box((0, 0, 1, 1, 0))).shape == (0, 1)
    full = rotated_bev_iou(a, b)
    assert full.shape == (4, 4)
    assert torch.equal(full.diagonal(), out)
    with pytest.raises(ValueError):
        paired_rotated_bev_iou(a, b[:3])


def np_corners(b: np.ndarray) -> np.ndarray:
    """Corners [N, 4, 2] of (cx, cy, l, w, yaw) boxes, yaw counter-clockwise."""
    cx, cy, l, w, yaw = b.T
    local = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]])
    lx, ly = local[:, 0] * l[:, None], local[:, 1] * w[:, None]
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    return np.stack([cx[:, None] + c * lx - s * ly, cy[:, None] + s * lx + c * ly], -1)


def shapely_inter(pa, pb):
    """Intersection area. GEOS's floating overlay can fail on exactly collinear edges (a MULTIPOINT,
    or an area above either box's, for a box nested in another with shared sides): use its
    snap-rounding overlay on a 1e-12 grid, which is robust and moves areas by about 1e-11."""
    return shapely.area(shapely.intersection(pa, pb, grid_size=1e-12))


def shapely_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    inter = shapely_inter(shapely.polygons(np_corners(a)), shapely.polygons(np_corners(b)))
    union = a[:, 2] * a[:, 3] + b[:, 2] * b[:, 3] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def random_pairs(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    def boxes(k: int, offset: float = 0.0) -> np.ndarray:
        return np.stack([rng.uniform(-3, 3, k) + offset, rng.uniform(-3, 3, k), rng.uniform(0.2, 5, k), rng.uniform(0.2, 5, k),
                         rng.uniform(-4, 4, k)], 1)  # fmt: skip

    a, b = boxes(n), boxes(n)
    k = n // 8
    parts = [slice(i * k, (i + 1) * k) for i in range(8)]
    # near copies: every field perturbed by 1e-15 .. 1e-4
    a_, p = a[parts[0]], parts[0]
    b[p] = a_ + rng.normal(0, 1, a_.shape) * 10.0 ** rng.integers(-15, -3, (k, 1))
    # same centre region, yaw differing by a multiple of pi/2 (parallel edges)
    p = parts[1]
    b[p, 4] = a[p, 4] + rng.choice([0, math.pi, math.pi / 2, -math.pi / 2, 2 * math.pi], k)
    # touching edge to edge, same (or opposite) yaw, sliding along the shared edge
    p = parts[2]
    yaw = a[p, 4]
    along = rng.uniform(-1, 1, k) * (a[p, 3] + b[p, 3]) / 2
    gap = (a[p, 2] + b[p, 2]) / 2
    b[p, 0] = a[p, 0] + gap * np.cos(yaw) - along * np.sin(yaw)
    b[p, 1] = a[p, 1] + gap * np.sin(yaw) + along * np.cos(yaw)
    b[p, 4] = yaw + rng.choice([0, math.pi], k)
    # corner to corner, axis aligned
    p = parts[3]
    a[p, 4], b[p, 4] = 0.0, 0.0
    b[p, 0] = a[p, 0] + (a[p, 2] + b[p, 2]) / 2
    b[p, 1] = a[p, 1] + (a[p, 3] + b[p, 3]) / 2
    # thin boxes
    p = parts[4]
    a[p, 3] = 10.0 ** rng.uniform(-9, -3, k)
    # nested with a shared side, yaw equal
    p = parts[5]
    b[p, 4] = a[p, 4]
    b[p, 2] = a[p, 2] * rng.uniform(0.2, 1, k)
    b[p, 3] = a[p, 3]
    shift = (a[p, 2] - b[p, 2]) / 2
    b[p, 0] = a[p, 0] + shift * np.cos(a[p, 4])
    b[p, 1] = a[p, 1] + shift * np.sin(a[p, 4])
    # far from the origin (KITTI camera z up to 70 m)
    p = parts[6]
    a[p, 0] += 60
    b[p, 0] = a[p, 0] + rng.uniform(-2, 2, k)
    # a corner of one box on an edge of the other: b turned 45 degrees, its corner on a's side
    p = parts[7]
    b[p, 2] = b[p, 3] = rng.uniform(0.5, 2, k)
    b[p, 4] = a[p, 4] + math.pi / 4
    r = a[p, 2] / 2 + b[p, 2] / math.sqrt(2)
    b[p, 0] = a[p, 0] + r * np.cos(a[p, 4])
    b[p, 1] = a[p, 1] + r * np.sin(a[p, 4])
    return a, b


def test_iou_matches_shapely():
    rng = np.random.default_rng(7)
    a, b = random_pairs(rng, 2400)
    mine = paired_rotated_bev_iou(torch.from_numpy(a), torch.from_numpy(b)).numpy()
    ref = shapely_iou(a, b)
    assert np.abs(mine - ref).max() < 1e-9
    swapped = paired_rotated_bev_iou(torch.from_numpy(b), torch.from_numpy(a)).numpy()
    assert np.abs(swapped - ref).max() < 1e-9
    assert (ref > 0).mean() > 0.3 and ((ref > 0) & (ref < 1e-3)).any()  # the cases are not all trivial


def test_intersection_matches_shapely():
    rng = np.random.default_rng(11)
    a, b = random_pairs(rng, 800)
    mine = paired_rotated_bev_intersection(torch.from_numpy(a), torch.from_numpy(b)).numpy()
    ref = shapely_inter(shapely.polygons(np_corners(a)), shapely.polygons(np_corners(b)))
    assert np.abs(mine - ref).max() < 1e-9


def box3(*rows: tuple[float, ...]) -> torch.Tensor:
    return torch.tensor(rows, dtype=torch.float64).reshape(-1, 7)


def test_iou_3d_hand_cases():
    def iou(a, b):
        return float(paired_iou_3d(box3(a), box3(b))[0])

    assert iou((1, 2, 0.5, 4, 2, 1.5, 0.3), (1, 2, 0.5, 4, 2, 1.5, 0.3)) == pytest.approx(1.0, abs=1e-12)
    assert iou((0, 0, 0, 2, 2, 2, 0), (0, 0, 1, 2, 2, 2, 0)) == pytest.approx(1 / 3, abs=1e-12)  # half the height
    assert iou((0, 0, 0, 2, 2, 2, 0), (1, 0, 1, 2, 2, 2, 0)) == pytest.approx(1 / 7, abs=1e-12)  # a quarter of the volume
    assert iou((0, 0, 0, 2, 2, 2, 0), (0, 0, 2, 2, 2, 2, 0)) == pytest.approx(0.0, abs=1e-12)  # stacked, touching
    assert iou((0, 0, 0, 2, 2, 2, 0), (0, 0, 5, 2, 2, 2, 0)) == 0.0
    assert iou((0, 0, 0, 4, 4, 4, 0.2), (0, 0, 0, 2, 2, 2, 0.2)) == pytest.approx(1 / 8, abs=1e-12)  # inside
    assert iou((0, 0, 0, 2, 2, 0, 0), (0, 0, 0, 2, 2, 2, 0)) == 0.0  # no height
    with pytest.raises(ValueError, match=r"Tensor\[P, 7\]"):
        paired_iou_3d(box((0, 0, 1, 1, 0)), box((0, 0, 1, 1, 0)))


def test_iou_3d_matches_shapely():
    rng = np.random.default_rng(5)
    a, b = random_pairs(rng, 1200)
    n = len(a)
    za, ha = rng.uniform(-1, 1, n), rng.uniform(0.1, 3, n)
    zb, hb = za + rng.uniform(-2, 2, n) * (ha + 1) / 2, rng.uniform(0.1, 3, n)
    k = n // 4  # same vertical extent; and touching on top
    zb[:k], hb[:k] = za[:k], ha[:k]
    zb[k : 2 * k] = za[k : 2 * k] + (ha[k : 2 * k] + hb[k : 2 * k]) / 2
    a3 = np.stack([a[:, 0], a[:, 1], za, a[:, 2], a[:, 3], ha, a[:, 4]], 1)
    b3 = np.stack([b[:, 0], b[:, 1], zb, b[:, 2], b[:, 3], hb, b[:, 4]], 1)
    area = shapely_inter(shapely.polygons(np_corners(a)), shapely.polygons(np_corners(b)))
    dz = np.clip(np.minimum(za + ha / 2, zb + hb / 2) - np.maximum(za - ha / 2, zb - hb / 2), 0, None)
    inter = area * dz
    ref = inter / (a[:, 2] * a[:, 3] * ha + b[:, 2] * b[:, 3] * hb - inter)
    mine = paired_iou_3d(torch.from_numpy(a3), torch.from_numpy(b3)).numpy()
    assert np.abs(mine - ref).max() < 1e-9
    assert np.abs(paired_iou_3d(torch.from_numpy(b3), torch.from_numpy(a3)).numpy() - ref).max() < 1e-9
    assert (ref > 0).mean() > 0.2 and (ref[: 2 * k] < np.abs(shapely_iou(a, b)[: 2 * k]) + 1e-12).all()
    full = iou_3d(torch.from_numpy(a3[:20]), torch.from_numpy(b3[:30])).numpy()
    pairs = paired_iou_3d(torch.from_numpy(np.repeat(a3[:20], 30, 0)), torch.from_numpy(np.tile(b3[:30], (20, 1)))).numpy()
    assert np.abs(full - pairs.reshape(20, 30)).max() == 0.0


def test_3d_ap_needs_the_height_right():
    gts = cars(50, 1)
    dets_same = [[as_det(o, 0.9) for o in f] for f in gts]
    dets_up = [[as_det(o, 0.9, location=(o.location[0], o.location[1] - 0.5, o.location[2])) for o in f] for f in gts]
    assert evaluate(gts, dets_same, metric="3d").ap("Car") == pytest.approx(1.0)
    assert evaluate(gts, dets_up, metric="bev").ap("Car") == pytest.approx(1.0)  # the footprint is right
    assert evaluate(gts, dets_up, metric="3d").ap("Car") == 0.0  # IoU (1.5 - 0.5) / (1.5 + 0.5) = 0.5 < 0.7
    assert evaluate(gts, dets_up, metric="3d", min_overlap=0.45).ap("Car") == pytest.approx(1.0)
    with pytest.raises(ValueError, match="metric must be one of"):
        evaluate(gts, dets_same, metric="2d")


def test_all_pairs_equals_paired():
    rng = np.random.default_rng(3)
    a, b = random_pairs(rng, 80)
    full = rotated_bev_iou(torch.from_numpy(a[:30]), torch.from_numpy(b[:50])).numpy()
    ref = shapely_iou(np.repeat(a[:30], 50, 0), np.tile(b[:50], (30, 1))).reshape(30, 50)
    assert np.abs(full - ref).max() < 1e-9


# ----------------------------------------------------------------------------------------------
# A plain reference of the devkit (kitti_object_eval_python: clean_data, compute_statistics_jit,
# get_thresholds, eval_class, get_mAP / get_mAP_R40), loops and shapely only
# ----------------------------------------------------------------------------------------------

REF_MIN_HEIGHT = [40, 25, 25]
REF_MAX_OCCLUSION = [0, 1, 2]
REF_MAX_TRUNCATION = [0.15, 0.3, 0.5]


def ref_polygon(o: KittiObject):
    """The devkit's rbbox_to_corners on (x, z, l, w, ry): the rectangle turned clockwise by ry."""
    x, z, l, w, a = o.location[0], o.location[2], o.l, o.w, o.rotation_y
    c, s = math.cos(a), math.sin(a)
    pts = [(c * dx + s * dy + x, -s * dx + c * dy + z) for dx, dy in [(-l / 2, -w / 2), (-l / 2, w / 2), (l / 2, w / 2), (l / 2, -w / 2)]]
    return shapely.Polygon(pts)


def ref_overlaps(gts: list[KittiObject], dets: list[KittiObject], metric: str = "bev") -> list[list[float]]:
    """The devkit's bev_box_overlap, or d3_box_overlap: the footprint overlap times the overlap of
    [y - h, y], over the union of the volumes."""
    out = []
    for d in dets:
        row = []
        for g in gts:
            inter = float(shapely_inter(ref_polygon(d), ref_polygon(g)))
            if metric == "bev":
                union = d.l * d.w + g.l * g.w - inter
            else:
                iw = min(d.location[1], g.location[1]) - max(d.location[1] - d.h, g.location[1] - g.h)
                inter = inter * iw if iw > 0 else 0.0
                union = d.l * d.w * d.h + g.l * g.w * g.h - inter
            row.append(inter / union if union > 0 else 0.0)
        out.append(row)
    return out


def ref_clean(gts, dets, cls: str, diff: int):
    name = cls.lower()
    ignored_gt, ignored_dt, num_valid = [], [], 0
    for g in gts:
        gname = g.type.lower()
        height = g.bbox[3] - g.bbox[1]
        if gname == name:
            valid = 1
        elif name == "pedestrian" and gname == "person_sitting":
            valid = 0
        elif name == "car" and gname == "van":
            valid = 0
        else:
            valid = -1
        ignore = g.occluded > REF_MAX_OCCLUSION[diff] or g.truncated > REF_MAX_TRUNCATION[diff] or height <= REF_MIN_HEIGHT[diff]
        if valid == 1 and not ignore:
            ignored_gt.append(0)
            num_valid += 1
        elif valid == 0 or (ignore and valid == 1):
            ignored_gt.append(1)
        else:
            ignored_gt.append(-1)
    for d in dets:
        valid = 1 if d.type.lower() == name else -1
        height = abs(d.bbox[3] - d.bbox[1])
        if height < REF_MIN_HEIGHT[diff]:
            ignored_dt.append(1)
        elif valid == 1:
            ignored_dt.append(0)
        else:
            ignored_dt.append(-1)
    return num_valid, ignored_gt, ignored_dt


def ref_statistics(overlaps, scores, ignored_gt, ignored_det, min_overlap, thresh, compute_fp):
    NO = -math.inf
    n_det = len(scores)
    assigned = [False] * n_det
    below = [compute_fp and s < thresh for s in scores]
    tp = fp = 0
    tp_scores = []
    for i in range(len(ignored_gt)):
        if ignored_gt[i] == -1:
            continue
        det_idx, valid, max_overlap, assigned_ignored = -1, NO, 0.0, False
        for j in range(n_det):
            if ignored_det[j] == -1 or assigned[j] or below[j]:
                continue
            o = overlaps[j][i]
            if not compute_fp and o > min_overlap and scores[j] > valid:
                det_idx, valid = j, scores[j]
            elif compute_fp and o > min_overlap and (o > max_overlap or assigned_ignored) and ignored_det[j] == 0:
                max_overlap, det_idx, valid, assigned_ignored = o, j, 1, False
            elif compute_fp and o > min_overlap and valid == NO and ignored_det[j] == 1:
                det_idx, valid, assigned_ignored = j, 1, True
        if valid == NO and ignored_gt[i] == 0:
            pass  # a false negative
        elif valid != NO and (ignored_gt[i] == 1 or ignored_det[det_idx] == 1):
            assigned[det_idx] = True
        elif valid != NO:
            tp += 1
            tp_scores.append(scores[det_idx])
            assigned[det_idx] = True
    if compute_fp:
        for j in range(n_det):
            if not (assigned[j] or ignored_det[j] == -1 or ignored_det[j] == 1 or below[j]):
                fp += 1
    return tp, fp, tp_scores


def ref_thresholds(scores, num_gt):
    scores = sorted(scores, reverse=True)
    current, out = 0.0, []
    for i, s in enumerate(scores):
        l_recall = (i + 1) / num_gt
        r_recall = (i + 2) / num_gt if i < len(scores) - 1 else l_recall
        if (r_recall - current) < (current - l_recall) and i < len(scores) - 1:
            continue
        out.append(s)
        current += 1 / 40.0
    return out


def ref_ap(gt_frames, det_frames, cls, diff, min_overlap, metric: str = "bev") -> tuple[float, float, int]:
    overlaps = [ref_overlaps(g, d, metric) for g, d in zip(gt_frames, det_frames)]
    cleaned = [ref_clean(g, d, cls, diff) for g, d in zip(gt_frames, det_frames)]
    scores = [[o.score for o in d] for d in det_frames]
    num_valid = sum(c[0] for c in cleaned)
    if num_valid == 0:
        return math.nan, math.nan, 0
    tp_scores = []
    for f in range(len(gt_frames)):
        tp_scores += ref_statistics(overlaps[f], scores[f], cleaned[f][1], cleaned[f][2], min_overlap, 0.0, False)[2]
    thresholds = ref_thresholds(tp_scores, num_valid)
    precision = np.zeros(41)
    for t, thresh in enumerate(thresholds):
        tp = fp = 0
        for f in range(len(gt_frames)):
            a, b, _ = ref_statistics(overlaps[f], scores[f], cleaned[f][1], cleaned[f][2], min_overlap, thresh, True)
            tp, fp = tp + a, fp + b
        precision[t] = tp / (tp + fp) if tp + fp else math.nan  # numpy's 0 / 0 in the devkit
    for t in range(len(thresholds)):
        precision[t] = np.max(precision[t:])  # NaN wins, as in np.max
    return float(precision[1:].sum()) / 40, float(precision[0::4].sum()) / 11, num_valid


# ----------------------------------------------------------------------------------------------
# Random frames
# ----------------------------------------------------------------------------------------------

DIMS = {"car": (1.5, 1.6, 3.9), "van": (2.2, 1.9, 5.0), "pedestrian": (1.7, 0.6, 0.8), "person_sitting": (1.2, 0.6, 0.8),
        "cyclist": (1.7, 0.6, 1.8), "dontcare": (1.0, 1.0, 1.0), "truck": (3.0, 2.5, 9.0)}  # fmt: skip
GT_TYPES = ["Car", "Car", "Car", "Van", "Pedestrian", "Pedestrian", "Person_sitting", "Cyclist", "Cyclist", "DontCare", "Truck"]
NEIGHBOUR = {"Car": "Van", "Van": "Car", "Pedestrian": "Person_sitting", "Person_sitting": "Pedestrian"}
HEIGHTS = [18.0, 24.9, 25.0, 25.1, 30.0, 40.0, 40.5, 60.0, 90.0]


def make_obj(type_, x, z, h, w, l, ry, height, truncated=0.0, occluded=0, score=None, y1=100.0) -> KittiObject:
    return KittiObject(type=type_, truncated=truncated, occluded=occluded, alpha=-10.0, bbox=(300.0, y1, 400.0, y1 + height),
                       h=h, w=w, l=l, location=(x, 1.6, z), rotation_y=ry, score=score)  # fmt: skip


def random_frame(rng: np.random.Generator, spread: float = 8.0) -> tuple[list[KittiObject], list[KittiObject]]:
    """Ground truths of every kind in a (2 spread) x (1.5 spread) m patch, some in overlapping pairs
    ("twins"); detections: noisy copies (some renamed, some exact duplicates), false positives,
    coarse scores (ties), heights around the difficulty limits; all in random order."""

    def place() -> tuple[float, float]:
        return float(rng.uniform(-spread, spread)), float(rng.uniform(20 - 1.5 * spread, 20))

    def height() -> float:
        return float(rng.choice(HEIGHTS))

    gts = []
    for _ in range(int(rng.integers(0, 8))):
        t = str(rng.choice(GT_TYPES))
        h, w, l = (v * rng.uniform(0.9, 1.1) for v in DIMS[t.lower()])
        truncated = float(rng.choice([0.0, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5, 0.6]))
        obj = make_obj(t, *place(), h, w, l, rng.uniform(-math.pi, math.pi), height(), truncated, int(rng.integers(0, 4)))
        gts.append(obj)
        if rng.random() < 0.25 and t != "DontCare":  # a twin: the same place, same or neighbouring type
            twin = NEIGHBOUR.get(t, t) if rng.random() < 0.5 else t
            x, z = obj.location[0] + rng.normal(0, 0.05), obj.location[2] + rng.normal(0, 0.05)
            gts.append(make_obj(twin, x, z, h, w, l, obj.rotation_y + rng.normal(0, 0.03), height(), 0.0, int(rng.integers(0, 2))))
    dets = []
    scores = np.round(rng.uniform(0, 1, 256), 1)  # coarse scores: many ties
    for g in gts:
        if g.type == "DontCare" and rng.random() < 0.7:
            continue
        for _ in range(int(rng.choice([0, 1, 1, 1, 2]))):
            name = {"Van": "Car", "Person_sitting": "Pedestrian"}.get(g.type, g.type) if rng.random() < 0.6 else g.type
            if rng.random() < 0.1:
                name = str(rng.choice(["Car", "Pedestrian", "Cyclist"]))
            if rng.random() < 0.1:
                name = name.lower()
            sigma = float(rng.choice([0.0, 0.02, 0.1, 0.3]))
            x, z = g.location[0] + rng.normal(0, sigma), g.location[2] + rng.normal(0, sigma)
            w, l = g.w * (1 + rng.normal(0, sigma / 4)), g.l * (1 + rng.normal(0, sigma / 4))
            d = make_obj(name, x, z, g.h, w, l, g.rotation_y + rng.normal(0, sigma), height(), score=float(scores[len(dets)]))
            dets.append(d)
            if rng.random() < 0.1:  # an exact duplicate: ties in overlap and score
                dets.append(d)
    for _ in range(int(rng.integers(0, 4))):  # false positives
        t = str(rng.choice(["Car", "Pedestrian", "Cyclist"]))
        dets.append(make_obj(t, *place(), *DIMS[t.lower()], rng.uniform(-3, 3), height(), score=float(scores[len(dets)])))
    order = rng.permutation(len(dets))
    return gts, [dets[i] for i in order]


def lifted(o: KittiObject, rng: np.random.Generator) -> KittiObject:
    """``o`` moved up or down (camera y) and its height changed: the 3D overlap differs from the BEV one."""
    x, y, z = o.location
    return as_det(o, o.score, location=(x, y + float(rng.choice([0.0, 0.0, 0.1, -0.3, 0.8])), z),
                  h=o.h * float(rng.choice([1.0, 1.0, 0.8, 1.3])))  # fmt: skip


@pytest.mark.parametrize("seed,metric", [(0, "bev"), (1, "bev"), (2, "bev"), (0, "3d"), (1, "3d")])
def test_matches_plain_devkit_reference(seed: int, metric: str):
    rng = np.random.default_rng(seed)
    frames = [random_frame(rng) for _ in range(30)] + [([], []), ([], random_frame(rng)[1]), (random_frame(rng)[0], [])]
    gt_objs, det_objs = [f[0] for f in frames], [f[1] for f in frames]
    if metric == "3d":
        det_objs = [[lifted(d, rng) for d in dets] for dets in det_objs]
    overlap = {"Car": 0.7, "Pedestrian": 0.5, "Cyclist": 0.5}
    result = kitti_bev_ap([KittiFrameObjects.from_objects(g) for g in gt_objs], [KittiFrameObjects.from_objects(d) for d in det_objs],
                          metric=metric)  # fmt: skip
    assert result.min_overlap == (0.7, 0.5, 0.5) and result.metric == metric
    nonzero = 0
    for ci, cls in enumerate(result.classes):
        for di in range(3):
            r40, r11, num_valid = ref_ap(gt_objs, det_objs, cls, di, overlap[cls], metric)
            assert int(result.num_gt[ci, di]) == num_valid
            got40, got11 = float(result.ap_r40[ci, di]), float(result.ap_r11[ci, di])
            assert got40 == pytest.approx(r40, abs=1e-9, nan_ok=True), (cls, di)
            assert got11 == pytest.approx(r11, abs=1e-9, nan_ok=True), (cls, di)
            nonzero += r40 > 0
    assert nonzero >= 5  # the frames exercise the matching, not only empty cases


# ----------------------------------------------------------------------------------------------
# Hand cases
# ----------------------------------------------------------------------------------------------

CLASS_DIMS = {"Car": (1.5, 1.6, 3.9), "Pedestrian": (1.7, 0.6, 0.8), "Cyclist": (1.7, 0.6, 1.8)}


def spaced(type_: str, k: int, **kw) -> KittiObject:
    """The k-th object of a frame, 10 m apart from the others, valid at every difficulty."""
    h, w, l = CLASS_DIMS.get(type_, (1.5, 1.6, 3.9))
    return make_obj(type_, 10.0 * k, 20.0, h, w, l, 0.2 * k, kw.pop("height", 60.0), **kw)


def as_det(o: KittiObject, score: float, **changes) -> KittiObject:
    fields = {**o.__dict__, "score": score, **changes}
    return KittiObject(**fields)


def bev_iou(a: KittiObject, b: KittiObject) -> float:
    return float(rotated_bev_iou(KittiFrameObjects.from_objects([a]).bev_boxes(), KittiFrameObjects.from_objects([b]).bev_boxes()))


def evaluate(gt_objs, det_objs, **kw) -> KittiBEVResult:
    return kitti_bev_ap([KittiFrameObjects.from_objects(g) for g in gt_objs], [KittiFrameObjects.from_objects(d) for d in det_objs], **kw)


def cars(n_frames: int, per_frame: int) -> list[list[KittiObject]]:
    return [[spaced("Car", k) for k in range(per_frame)] for _ in range(n_frames)]


def test_perfect_detections_every_class_and_difficulty():
    # 15 frames x 3 objects of each class: 45 valid ground truths per class (the devkit needs >= 41).
    gts = [[spaced(c, 3 * ci + k) for ci, c in enumerate(CLASS_DIMS) for k in range(3)] for _ in range(15)]
    rng = np.random.default_rng(0)
    dets = [[as_det(o, float(rng.uniform(0.1, 1))) for o in frame] for frame in gts]
    result = evaluate(gts, dets)
    assert torch.equal(result.num_gt, torch.full((3, 3), 45))
    assert torch.equal(result.ap_r40, torch.ones(3, 3, dtype=torch.float64))
    assert torch.equal(result.ap_r11, torch.ones(3, 3, dtype=torch.float64))
    assert result.mean("hard", "R11") == 1.0


def test_few_ground_truths_devkit_quirk():
    # 3 perfect cars: thresholds at recall 1/3, 2/3, 1 fill precision points 0, 1, 2 only (the rule
    # advances one point of 1/40 per threshold), so R40 = 2/40 and R11 = 1/11 (point 0).
    gts = cars(1, 3)
    result = evaluate(gts, [[as_det(o, 0.9 - 0.1 * k) for k, o in enumerate(gts[0])]], classes=("Car",))
    assert result.ap("Car", "moderate", "R40") == pytest.approx(2 / 40, abs=1e-12)
    assert result.ap("Car", "moderate", "R11") == pytest.approx(1 / 11, abs=1e-12)
    # 40 perfect cars: 40 thresholds, point 40 stays 0.
    gts = cars(10, 4)
    dets = [[as_det(o, 0.01 * (4 * f + k + 1)) for k, o in enumerate(fr)] for f, fr in enumerate(gts)]
    result = evaluate(gts, dets, classes=("Car",))
    assert result.ap("Car", "easy", "R40") == pytest.approx(39 / 40, abs=1e-12)
    assert result.ap("Car", "easy", "R11") == pytest.approx(10 / 11, abs=1e-12)


def test_no_detections_is_zero():
    result = evaluate(cars(12, 4), [[] for _ in range(12)])
    assert result.to_dict()["Car"]["moderate"] == {"R40": 0.0, "R11": 0.0, "num_gt": 48}


def test_half_the_cars_detected():
    # 80 valid cars, the 40 first of them detected exactly (distinct scores, no false positive), so
    # precision is 1 at every threshold and AP counts the thresholds. With N = 80 and the i-th TP
    # score (i from 0) at recall l = (i+1)/80, r = (i+2)/80, the devkit skips it while
    # r - c < c - l, i.e. 2i + 3 < 4k for the current recall c = k/40 after k thresholds:
    # i = 0 (k=0) and i = 1 (k=1) are taken, then i = 2 is skipped (7 < 8), i = 3 taken (9 >= 8),
    # and so on: every odd i (i = 2k - 3) up to i = 39, the last one, which is always taken.
    # Thresholds: i = 0 plus the 20 odd i in 1..39 = 21, so precision points 0..20 are 1, the rest 0:
    # R40 = 20 / 40 = 0.5 and R11 = (points 0, 4, 8, 12, 16, 20) 6 / 11.
    gts = cars(20, 4)
    dets = [[as_det(o, 0.5 + 0.01 * (2 * f + k)) for k, o in enumerate(fr) if k < 2] for f, fr in enumerate(gts)]
    scores = torch.tensor([0.5 + 0.01 * i for i in range(40)], dtype=torch.float64)
    assert get_thresholds(scores, 80).numel() == 21
    result = evaluate(gts, dets, classes=("Car",))
    for d in DIFFICULTIES:
        assert result.ap("Car", d, "R40") == 0.5
        assert result.ap("Car", d, "R11") == pytest.approx(6 / 11, abs=1e-12)


def test_overlap_equal_to_the_threshold_is_no_match():
    # gt 3.5 m x 2 m inside a 4 m x 2.5 m detection with the same centre: IoU = 7 / 10 exactly.
    gt = make_obj("Car", 0.0, 20.0, 1.5, 2.0, 3.5, 0.0, 60.0)
    exact = as_det(gt, 0.9, w=2.5, l=4.0)
    assert bev_iou(exact, gt) == 0.7
    result = evaluate([[gt]] * 45, [[exact]] * 45, classes=("Car",))
    assert result.ap("Car", "easy", "R40") == 0.0 and result.ap("Car", "easy", "R11") == 0.0
    result = evaluate([[gt]] * 45, [[as_det(gt, 0.9, w=2.5, l=3.9)]] * 45, classes=("Car",))  # IoU 7 / 9.75
    assert result.ap("Car", "easy", "R40") == 1.0
    # Pedestrian at 0.5: gt 1 x 1 in a 2 x 1 detection
    ped = make_obj("Pedestrian", 0.0, 20.0, 1.7, 1.0, 1.0, 0.0, 60.0)
    result = evaluate([[ped]] * 45, [[as_det(ped, 0.9, l=2.0)]] * 45, classes=("Pedestrian",))
    assert result.ap("Pedestrian", "easy", "R40") == 0.0
    result = evaluate([[ped]] * 45, [[as_det(ped, 0.9, l=2.0)]] * 45, classes=("Pedestrian",), min_overlap=0.49)
    assert result.ap("Pedestrian", "easy", "R40") == 1.0


def _perfect_cars_plus(extra_gt: list[KittiObject], extra_det: list[KittiObject], **kw) -> KittiBEVResult:
    gts = cars(15, 3)
    dets = [[as_det(o, 0.5 + 0.001 * k) for k, o in enumerate(fr)] for fr in gts]
    gts[0] = gts[0] + extra_gt
    dets[0] = dets[0] + extra_det
    return evaluate(gts, dets, classes=("Car",), **kw)


def test_car_detection_on_a_van_is_neither_tp_nor_fp():
    van = make_obj("Van", -30.0, 20.0, 2.2, 1.9, 5.0, 0.4, 60.0)
    result = _perfect_cars_plus([van], [as_det(van, 0.99, type="Car")])
    assert torch.equal(result.ap_r40, torch.ones(1, 3, dtype=torch.float64))
    assert result.num_gt.tolist() == [[45, 45, 45]]
    # the same detection on a DontCare region (or a Truck) is a false positive at every threshold:
    # precision 45 / 46 everywhere
    for other in ("DontCare", "Truck"):
        result = _perfect_cars_plus([as_det(van, None, type=other)], [as_det(van, 0.99, type="Car")])
        assert result.ap("Car", "moderate", "R40") == pytest.approx(45 / 46, abs=1e-12)
        assert result.ap("Car", "moderate", "R11") == pytest.approx(45 / 46, abs=1e-12)


def test_small_detection_is_ignored():
    far = make_obj("Car", -30.0, 40.0, 1.5, 1.6, 3.9, 0.0, 60.0)  # on no ground truth
    result = _perfect_cars_plus([], [as_det(far, 0.99, bbox=(300.0, 100.0, 400.0, 120.0))])  # 20 px
    assert result.ap_r40.tolist() == [[1.0, 1.0, 1.0]]
    result = _perfect_cars_plus([], [as_det(far, 0.99, bbox=(300.0, 100.0, 400.0, 130.0))])  # 30 px
    assert result.ap("Car", "easy") == 1.0  # below 40 px: ignored at easy
    assert result.ap("Car", "moderate") == pytest.approx(45 / 46, abs=1e-12)
    assert result.ap("Car", "hard") == pytest.approx(45 / 46, abs=1e-12)


def test_hard_ground_truth_is_ignored_not_missed():
    # 45 perfect cars plus an occluded (2) car without detection: a miss only at hard.
    occluded = make_obj("Car", -30.0, 20.0, 1.5, 1.6, 3.9, 0.0, 60.0, occluded=2)
    result = _perfect_cars_plus([occluded], [])
    assert result.num_gt.tolist() == [[45, 45, 46]]
    assert result.ap_r40[0, :2].tolist() == [1.0, 1.0]
    assert result.ap("Car", "hard") < 1.0
    # detected, it is neither a TP nor an FP at easy / moderate
    result = _perfect_cars_plus([occluded], [as_det(occluded, 0.99)])
    assert result.ap_r40.tolist() == [[1.0, 1.0, 1.0]]


def test_class_without_ground_truth_is_nan_and_left_out_of_the_mean():
    gts = cars(15, 3)
    dets = [[as_det(o, 0.5) for o in fr] for fr in gts]
    dets[0] = dets[0] + [spaced("Pedestrian", 7, score=0.9)]  # a pedestrian detection, no pedestrian
    result = evaluate(gts, dets)
    assert result.num_gt[:, 1].tolist() == [45, 0, 0]
    assert math.isnan(result.ap("Pedestrian")) and math.isnan(result.ap("Cyclist", "hard", "R11"))
    assert result.mean() == 1.0 and result.mean("easy", "R11") == 1.0
    d = result.to_dict()
    assert math.isnan(d["Cyclist"]["easy"]["R40"]) and d["Cyclist"]["easy"]["num_gt"] == 0
    assert isinstance(d["Car"]["easy"]["R40"], float) and isinstance(d["Car"]["easy"]["num_gt"], int)
    nothing = evaluate([[]], [[]])
    assert math.isnan(nothing.mean()) and nothing.num_gt.sum() == 0


def test_footprint_follows_the_devkit_heading():
    # The devkit turns the (l, w) rectangle clockwise by rotation_y in camera (x, z): a detection
    # moved by d along (cos ry, -sin ry) overlaps (l - d) / (l + d); the mirrored move does not.
    ry, d, l = 0.6, 1.0, 4.0
    gt = make_obj("Car", 2.0, 20.0, 1.5, 1.6, l, ry, 60.0)
    along = as_det(gt, 0.5, location=(2.0 + d * math.cos(ry), 1.6, 20.0 - d * math.sin(ry)))
    mirrored = as_det(gt, 0.5, location=(2.0 + d * math.cos(ry), 1.6, 20.0 + d * math.sin(ry)))

    assert bev_iou(along, gt) == pytest.approx((l - d) / (l + d), abs=1e-12)
    assert bev_iou(mirrored, gt) < 0.5
    assert ref_overlaps([gt], [along])[0][0] == pytest.approx((l - d) / (l + d), abs=1e-9)


def test_frame_objects_and_arguments():
    frame = KittiFrameObjects.from_objects([spaced("Car", 0), spaced("Van", 1, score=0.3)])
    assert len(frame) == 2 and frame.names == ("Car", "Van")
    assert frame.score.tolist() == [0.0, 0.3] and frame.occluded.dtype == torch.long
    assert frame.bev_boxes()[1].tolist() == pytest.approx([10.0, 20.0, 3.9, 1.6, -0.2])
    assert len(KittiFrameObjects.empty()) == 0 and len(KittiFrameObjects.from_objects([])) == 0
    with pytest.raises(ValueError, match="bbox"):
        KittiFrameObjects(("Car",), torch.zeros(1), torch.zeros(1, dtype=torch.long), torch.zeros(1, 3), torch.zeros(1, 3),
                          torch.zeros(1, 3), torch.zeros(1), torch.zeros(1))  # fmt: skip
    empty = KittiFrameObjects.empty()
    with pytest.raises(ValueError, match="frames"):
        kitti_bev_ap([empty], [])
    with pytest.raises(ValueError, match="min_overlap"):
        kitti_bev_ap([empty], [empty], classes=("Truck",))
    with pytest.raises(ValueError, match="min_overlap"):
        kitti_bev_ap([empty], [empty], min_overlap=-0.1)
    bad = KittiFrameObjects.from_objects([spaced("Car", 0, score=math.nan)])
    with pytest.raises(ValueError, match="finite"):
        kitti_bev_ap([empty], [bad])
    result = kitti_bev_ap([empty], [empty], classes=("Truck",), min_overlap=0.7)
    assert result.classes == ("Truck",) and math.isnan(result.ap("Truck"))


def test_precision_zero_over_zero_is_nan_as_in_the_devkit():
    # gt0 Van, gt1 Car, gt2 Van (4 m x 2 m along x at x = 0, 3, -3); Car detections A (0.9) at
    # x = -1.5 overlapping gt0 and gt2 (IoU 5/11 each), B (0.8) at x = 1.2 overlapping gt0 (0.54)
    # and gt1 (0.38). First pass (by score): gt0 takes A, gt1 takes B (a TP: threshold 0.8), gt2
    # none. Second pass at 0.8 (by overlap): gt0 takes B, gt1 finds none, gt2 takes A: TP = FP = 0,
    # precision 0 / 0 = NaN at point 0 (the only threshold), which R11 counts and R40 does not.
    def at(type_: str, x: float, score: float | None = None) -> KittiObject:
        return make_obj(type_, x, 20.0, 1.5, 2.0, 4.0, 0.0, 60.0, score=score)

    gts, dets = [[at("Van", 0.0), at("Car", 3.0), at("Van", -3.0)]], [[at("Car", -1.5, 0.9), at("Car", 1.2, 0.8)]]
    result = evaluate(gts, dets, classes=("Car",), min_overlap=0.3)
    assert result.num_gt.tolist() == [[1, 1, 1]]
    assert result.ap_r40.tolist() == [[0.0, 0.0, 0.0]] and result.ap_r11.isnan().all()
    assert result.mean() == 0.0 and math.isnan(result.mean("easy", "R11"))
    r40, r11, _ = ref_ap(gts, dets, "Car", 1, 0.3)
    assert r40 == 0.0 and math.isnan(r11)


def _car(x: float, score: float | None = None) -> KittiObject:
    return make_obj("Car", x, 20.0, 1.5, 2.0, 4.0, 0.0, 60.0, score=score)  # 4 m x 2 m along x


def test_score_ties_go_to_the_first_detection():
    # gt0 at x = 0, gt1 at x = 0.3; det A at -0.6 (IoU 0.74 with gt0, 0.63 with gt1), det B at 0.3
    # (0.86 with gt0, 1 with gt1), equal scores. First pass with [A, B]: gt0 takes A (the first of
    # equal scores), gt1 takes B: 2 TP scores, 2 thresholds. With [B, A]: gt0 takes B, gt1 finds
    # none: 1 threshold. Second pass (by overlap): gt0 takes B, gt1 none: TP 1, FP 1, precision
    # 1/2 at each threshold: R40 = 1/80 with two thresholds (point 1), 0 with one.
    gts = [[_car(0.0), _car(0.3)]]
    for dets, expected in (([_car(-0.6, 0.5), _car(0.3, 0.5)], 1 / 80), ([_car(0.3, 0.5), _car(-0.6, 0.5)], 0.0)):
        result = evaluate(gts, [dets], classes=("Car",))
        assert result.ap("Car", "easy") == pytest.approx(expected, abs=1e-15)
        assert result.ap("Car", "easy", "R11") == pytest.approx(0.5 / 11, abs=1e-15)
        assert ref_ap(gts, [dets], "Car", 0, 0.7)[0] == pytest.approx(expected, abs=1e-15)


def test_overlap_ties_go_to_the_first_detection():
    # gt0 at x = 0, gt1 at x = 1; A (0.9) at -0.5 and B (0.8) at 0.5 both overlap gt0 by exactly 7/9,
    # only B overlaps gt1 (7/9; A 5/11). First pass: gt0 takes A (score), gt1 takes B: thresholds
    # 0.9, 0.8. Second pass at 0.9: A alone, a TP (precision 1). At 0.8 with [A, B]: gt0 takes A (the
    # first of equal overlaps), gt1 takes B: precision 1, R40 = 2/40. With [B, A]: gt0 takes B, gt1
    # finds none, A is an FP: precision 1/2, made 1 at point 0 by the envelope: R40 = 1/80.
    gts = [[_car(0.0), _car(1.0)]]
    a, b = _car(-0.5, 0.9), _car(0.5, 0.8)
    assert bev_iou(a, gts[0][0]) == bev_iou(b, gts[0][0]) == pytest.approx(7 / 9, abs=1e-12)
    for dets, expected in (([a, b], 1 / 40), ([b, a], 1 / 80)):
        result = evaluate(gts, [dets], classes=("Car",))
        assert result.ap("Car", "moderate") == pytest.approx(expected, abs=1e-15)
        assert ref_ap(gts, [dets], "Car", 1, 0.7)[0] == pytest.approx(expected, abs=1e-15)


@pytest.mark.parametrize("n", [1, 2, 10, 40, 41])
def test_perfect_detections_of_few_ground_truths_cap_r40_at_n_minus_1_over_40(n):
    """The devkit's quantisation, which `ragno eval`'s note states: one score threshold per true positive's
    recall step, point 0 left out of R40: N <= 40 valid ground truths allow at most (N - 1) / 40."""
    gts = [[o] for fr in cars(15, 3) for o in fr][:n]
    dets = [[as_det(fr[0], 0.5 + 0.001 * k)] for k, fr in enumerate(gts)]
    result = evaluate(gts, dets, classes=("Car",))
    assert result.ap("Car", "moderate") == pytest.approx(min(n - 1, 40) / 40, abs=1e-12)


def test_eval_names_the_kitti_classes_too_small_for_ap_r40():
    from ragno.tasks.evaluate import EvalRow, few_ground_truths

    num = {"Car": {"easy": 0, "moderate": 12, "hard": 41}, "Pedestrian": {"easy": 1, "moderate": 1, "hard": 1}}
    row = EvalRow("m", "c", 64, "layers", "all", {}, 0.0, {}, 0, 1, kitti={"num_gt": num})
    note = few_ground_truths([row], ("Car", "Pedestrian"))
    assert "Car moderate N = 12, at most 27.5 %" in note and "Car hard" not in note and "Car easy" not in note
    assert note.count("Pedestrian") == 3 and "at most 0.0 %" in note

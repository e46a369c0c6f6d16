"""BEV average precision: hand-computed cases, an independent loop reference, torchmetrics, state sync."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from ragno.errors import ConfigError, DataError
from ragno.evaluation.metrics import (
    BEVAveragePrecision,
    bev_iou,
    gt_regions,
    in_dontcare,
    inside_fraction,
    projected_boxes,
    recall_points,
)
from ragno.models.decode import Proposals
from ragno.structures import IGNORE, Boxes

from factories import kitti_like_projection

MODES = ("r40", "r11", "r101")


def squares(xy_side: list[tuple[float, float, float]], labels: list[int] | None = None) -> Boxes:
    """Ground-truth boxes whose square region is centred at (x, y) with side s (yaw 0, l = w)."""
    n = len(xy_side)
    t = torch.tensor(xy_side, dtype=torch.float32).reshape(n, 3)
    side = t[:, 2] / math.sqrt(2)  # diagonal = s
    size = torch.stack([side, side, torch.full((n,), 1.5)], dim=1)
    center = torch.cat([t[:, :2], torch.full((n, 1), -0.9)], dim=1)
    return Boxes.create(center, size, torch.zeros(n), torch.tensor(labels if labels is not None else [0] * n))


def props(xy_side: list[tuple[float, float, float]], scores: list[float], labels: list[int] | None = None) -> Proposals:
    n = len(xy_side)
    t = torch.tensor(xy_side, dtype=torch.float32).reshape(n, 3)
    return Proposals(t[:, :2], t[:, 2], torch.tensor(scores, dtype=torch.float32).reshape(n),
                     torch.tensor(labels if labels is not None else [0] * n, dtype=torch.long))


def evaluate(frames: list[tuple[Proposals, Boxes]], **kw) -> dict[str, float]:
    m = BEVAveragePrecision(**kw)
    m.update([p for p, _ in frames], [t for _, t in frames])
    return {k: float(v) for k, v in m.compute().items()}


def same(a: dict[str, float], b: dict[str, float]) -> bool:
    """Equal results, NaN (a class without ground truth) equal to NaN."""
    return a.keys() == b.keys() and all((math.isnan(a[k]) and math.isnan(b[k])) or a[k] == b[k] for k in a)


# ---------------------------------------------------------------------------------------------- geometry


def test_bev_iou_of_known_squares():
    a = torch.tensor([[0.0, 0.0, 2.0, 2.0]])
    b = torch.tensor([[1.0, 0.0, 3.0, 2.0], [1.0, 1.0, 3.0, 3.0], [0.0, 0.0, 2.0, 2.0], [2.0, 0.0, 4.0, 2.0],
                      [0.5, 0.5, 1.5, 1.5], [5.0, 5.0, 5.0, 5.0]])
    # overlap 2 / union 6; 1 / 7; identical; touching; inside (1 / 4); degenerate
    assert torch.allclose(bev_iou(a, b), torch.tensor([[1 / 3, 1 / 7, 1.0, 0.0, 0.25, 0.0]]))
    assert bev_iou(a, torch.zeros(0, 4)).shape == (1, 0)


def test_gt_regions_square_and_tight():
    boxes = Boxes.create(torch.tensor([[10.0, 2.0, -1.0]] * 3), torch.tensor([[4.0, 2.0, 1.5]] * 3),
                         torch.tensor([0.0, math.pi / 2, math.pi / 4]), torch.tensor([0, 0, 0]))
    h = math.sqrt(20) / 2
    assert torch.allclose(gt_regions(boxes, "square"), torch.tensor([[10 - h, 2 - h, 10 + h, 2 + h]] * 3))
    d = 3 * math.cos(math.pi / 4)  # (l/2 + w/2) cos 45
    assert torch.allclose(gt_regions(boxes, "tight"), torch.tensor(
        [[8.0, 1.0, 12.0, 3.0], [9.0, 0.0, 11.0, 4.0], [10 - d, 2 - d, 10 + d, 2 + d]]), atol=1e-5)
    with pytest.raises(ConfigError, match="gt_region"):
        gt_regions(boxes, "round")


def test_tight_and_square_regions_change_the_match():
    # A 4 m x 1 m car: square region side sqrt(17); a proposal of that square matches it (IoU 1)
    # but overlaps the tight 4 x 1 box with IoU 4 / 17 only.
    car = Boxes.create(torch.tensor([[0.0, 0.0, -1.0]]), torch.tensor([[4.0, 1.0, 1.5]]), torch.zeros(1), torch.tensor([0]))
    p = props([(0.0, 0.0, math.sqrt(17))], [0.9])
    assert evaluate([(p, car)], gt_region="square")["AP/Car"] == pytest.approx(1.0)
    assert evaluate([(p, car)], gt_region="tight")["AP/Car"] == 0.0
    tight_square = props([(0.0, 0.0, 2.0)], [0.9])  # IoU with the 4 x 1 box: 2 / 6 < 0.5
    assert evaluate([(tight_square, car)], gt_region="tight", iou_threshold=0.3)["AP/Car"] == pytest.approx(1.0)


def test_recall_points():
    assert torch.equal(recall_points("r101"), torch.from_numpy(np.linspace(0.0, 1.0, 101)))  # pycocotools' recThrs
    assert torch.allclose(recall_points("r40"), torch.tensor([i / 40 for i in range(1, 41)], dtype=torch.float64))
    assert torch.allclose(recall_points("r11"), torch.tensor([i / 10 for i in range(11)], dtype=torch.float64))
    with pytest.raises(ConfigError, match="interpolation"):
        recall_points("r7")


# ------------------------------------------------------------------------------------- hand-computed AP


def perfect_frames() -> list[tuple[Proposals, Boxes]]:
    gts = [[(10.0, 0.0, 4.0), (20.0, 3.0, 1.0), (30.0, -5.0, 2.0)], [(15.0, 1.0, 4.5), (8.0, -2.0, 1.2)]]
    labels = [[0, 1, 2], [0, 1]]
    return [(props(g, [0.9 - 0.1 * i for i in range(len(g))], lab), squares(g, lab)) for g, lab in zip(gts, labels)]


@pytest.mark.parametrize("mode", MODES)
def test_perfect_detector_scores_one(mode):
    r = evaluate(perfect_frames(), interpolation=mode)
    assert r == {"AP/Car": 1.0, "AP/Pedestrian": 1.0, "AP/Cyclist": 1.0, "mAP": 1.0}


@pytest.mark.parametrize("mode", MODES)
def test_no_detections_score_zero(mode):
    frames = [(props([], []), t) for _, t in perfect_frames()]
    assert evaluate(frames, interpolation=mode) == {"AP/Car": 0.0, "AP/Pedestrian": 0.0, "AP/Cyclist": 0.0, "mAP": 0.0}


def test_class_without_ground_truth_is_nan_and_left_out_of_the_mean():
    frames = [(props([(10.0, 0.0, 4.0), (20.0, 0.0, 1.0)], [0.9, 0.8], [0, 1]), squares([(10.0, 0.0, 4.0)], [0]))]
    r = evaluate(frames)
    assert r["AP/Car"] == 1.0 and math.isnan(r["AP/Pedestrian"]) and math.isnan(r["AP/Cyclist"])
    assert r["mAP"] == 1.0
    assert math.isnan(evaluate([(props([], []), Boxes.empty())])["mAP"])


# One false positive ranked above the true positives, a third car missed: precision 0, 1/2, 2/3 at
# recall 0, 1/3, 2/3; the interpolated precision is 2/3 up to recall 2/3, then 0.
# r40: 26 of 40 points (1/40 .. 26/40 <= 2/3); r11: 7 of 11 (0 .. 0.6); r101: 67 of 101 (0 .. 0.66).
ONE_FP_ON_TOP = {"r40": 26 / 40 * 2 / 3, "r11": 7 / 11 * 2 / 3, "r101": 67 / 101 * 2 / 3}
# One false positive above every true positive, 4 cars, one missed: ranks TP FP TP FP TP... written
# as FP, TP, FP, TP, FP, TP: precision at the TPs 1/2, 2/4, 3/6 at recall 1/4, 2/4, 3/4.
# Interpolated precision 1/2 up to recall 3/4, then 0. r40: 30 points; r11: 8 (0 .. 0.7); r101: 76.
FP_ABOVE_EACH_TP = {"r40": 30 / 40 / 2, "r11": 8 / 11 / 2, "r101": 76 / 101 / 2}


@pytest.mark.parametrize("mode", MODES)
def test_one_false_positive_above_every_true_positive(mode):
    cars = [(10.0, 0.0, 4.0), (20.0, 5.0, 4.0), (30.0, -5.0, 4.0)]
    dets = props([(40.0, 0.0, 4.0), (10.0, 0.0, 4.0), (20.0, 5.0, 4.0)], [0.95, 0.9, 0.8])
    assert evaluate([(dets, squares(cars))], interpolation=mode)["AP/Car"] == pytest.approx(ONE_FP_ON_TOP[mode], abs=1e-12)

    cars4 = cars + [(12.0, 10.0, 4.0)]
    fps = [(40.0, 0.0, 4.0), (40.0, 10.0, 4.0), (40.0, 20.0, 4.0)]
    ranked = [fps[0], cars4[0], fps[1], cars4[1], fps[2], cars4[2]]
    dets = props(ranked, [0.9, 0.8, 0.7, 0.6, 0.5, 0.4])
    assert evaluate([(dets, squares(cars4))], interpolation=mode)["AP/Car"] == pytest.approx(FP_ABOVE_EACH_TP[mode], abs=1e-12)


# Duplicates: cars A, B; detections A (0.9), A again (0.8), B (0.7): TP FP TP, precision 1, 1/2, 2/3
# at recall 1/2, 1/2, 1: interpolated 1 up to recall 1/2, 2/3 above.
DUPLICATE = {"r40": (20 + 20 * 2 / 3) / 40, "r11": (6 + 5 * 2 / 3) / 11, "r101": (51 + 50 * 2 / 3) / 101}


@pytest.mark.parametrize("mode", MODES)
def test_duplicates_count_as_false_positives(mode):
    cars = [(10.0, 0.0, 4.0), (20.0, 5.0, 4.0)]
    dets = props([(10.0, 0.0, 4.0), (10.2, 0.1, 4.0), (20.0, 5.0, 4.0)], [0.9, 0.8, 0.7])
    m = BEVAveragePrecision(interpolation=mode)
    m.update([dets], [squares(cars)])
    assert float(m.compute()["AP/Car"]) == pytest.approx(DUPLICATE[mode], abs=1e-12)
    res = m.compute_result()
    assert res.tp[0] == 2 and res.fp[0] == 1 and res.num_gt[0] == 2 and res.num_det[0] == 3


@pytest.mark.parametrize("mode", MODES)
def test_frame_without_ground_truth(mode):
    # Frame 1 is detected perfectly; frame 2 has no ground truth and a detection scored above all:
    # FP, TP, TP for 2 cars: precision 0, 1/2, 2/3 at recall 0, 1/2, 1 -> 2/3 at every point.
    cars = [(10.0, 0.0, 4.0), (20.0, 5.0, 4.0)]
    frames = [(props(cars, [0.8, 0.7]), squares(cars)), (props([(10.0, 0.0, 4.0)], [0.9]), Boxes.empty()),
              (props([], []), Boxes.empty())]
    assert evaluate(frames, interpolation=mode)["AP/Car"] == pytest.approx(2 / 3, abs=1e-12)


def test_matching_stays_inside_a_frame_and_a_class():
    car = squares([(10.0, 0.0, 4.0)])
    # The detection sits on frame 0's car, but in frame 1.
    m = BEVAveragePrecision()
    m.update([props([], []), props([(10.0, 0.0, 4.0)], [0.9])], [car, Boxes.empty()])
    assert float(m.compute()["AP/Car"]) == 0.0
    # A pedestrian detection on a car is neither a car nor the pedestrian 20 m away.
    m = BEVAveragePrecision()
    m.update([props([(10.0, 0.0, 4.0)], [0.9], [1])], [squares([(10.0, 0.0, 4.0), (30.0, 0.0, 1.0)], [0, 1])])
    r = m.compute()
    assert float(r["AP/Car"]) == 0.0 and float(r["AP/Pedestrian"]) == 0.0


# --------------------------------------------------------------------------------- ignore and DontCare


def test_ignore_boxes_neither_reward_nor_penalise():
    cars = [(10.0, 0.0, 4.0), (20.0, 5.0, 4.0)]
    truck = (30.0, -5.0, 6.0)
    base = [(props([cars[0], (40.0, 0.0, 4.0), cars[1]], [0.9, 0.8, 0.7]), squares(cars))]
    ref = evaluate(base)
    assert 0 < ref["AP/Car"] < 1
    gt = squares(cars + [truck], [0, 0, IGNORE])
    # An undetected ignored box costs nothing; detections on it (two, scored above everything, one
    # of them a pedestrian) are dropped, not counted.
    on_truck = props([cars[0], (40.0, 0.0, 4.0), cars[1], truck, (30.5, -5.0, 6.0), truck],
                     [0.9, 0.8, 0.7, 0.99, 0.98, 0.97], [0, 0, 0, 0, 0, 1])
    assert same(evaluate([(base[0][0], gt)]), ref)
    m = BEVAveragePrecision()
    m.update([on_truck], [gt])
    assert same({k: float(v) for k, v in m.compute().items()}, ref)
    res = m.compute_result()
    assert res.ignored.tolist() == [2, 1, 0] and res.tp.tolist() == [2, 0, 0] and res.fp.tolist() == [1, 0, 0]
    # A detection that overlaps the ignored box with IoU < 0.5 is a false positive.
    off = props([cars[0], (40.0, 0.0, 4.0), cars[1], (33.0, -5.0, 6.0)], [0.9, 0.8, 0.7, 0.99])
    assert evaluate([(off, gt)])["AP/Car"] < ref["AP/Car"]


def test_a_car_on_an_ignored_box_still_matches_its_car_first():
    # A car next to (overlapping) an ignored box: the detection is a true positive, not ignored.
    gt = squares([(10.0, 0.0, 4.0), (10.5, 0.0, 4.0)], [0, IGNORE])
    m = BEVAveragePrecision()
    m.update([props([(10.2, 0.0, 4.0)], [0.9])], [gt])
    assert float(m.compute()["AP/Car"]) == 1.0 and m.compute_result().ignored[0] == 0


def test_projected_box_of_a_square():
    # Camera at the LiDAR looking along x (f = 720, principal point 621, 187.5): u = 621 - 720 y / x,
    # v = 187.5 - 720 z / x. Square x 19..21, y -1..1, z -1.7..0: nearest face x = 19 bounds all.
    P = kitti_like_projection()
    box, valid = projected_boxes(torch.tensor([[19.0, -1.0, 21.0, 1.0], [-1.0, -1.0, 1.0, 1.0]]), P.expand(2, 3, 4), (-1.7, 0.0))
    expected = [621 - 720 / 19, 187.5, 621 + 720 / 19, 187.5 + 720 * 1.7 / 19]
    assert torch.allclose(box[0], torch.tensor(expected), atol=1e-3)
    assert valid.tolist() == [True, False]  # the second straddles the camera


def test_dontcare_regions_neither_reward_nor_penalise():
    P = kitti_like_projection()
    u1, u2, v1, v2 = 621 - 720 / 19, 621 + 720 / 19, 187.5, 187.5 + 720 * 1.7 / 19
    cars = [(10.0, 5.0, 4.0), (30.0, -5.0, 4.0)]
    fp = (40.0, 10.0, 4.0)
    base = props([cars[0], fp, cars[1]], [0.9, 0.8, 0.7])
    ref = evaluate([(base, squares(cars))])
    hidden = (20.0, 0.0, 2.0)  # the square of test_projected_box_of_a_square
    dets = props([cars[0], fp, cars[1], hidden], [0.9, 0.8, 0.7, 0.99])
    around = torch.tensor([[u1 - 5, v1 - 5, u2 + 5, v2 + 5]])
    left_40 = torch.tensor([[u1 - 5, v1 - 5, u1 + 0.4 * (u2 - u1), v2 + 5]])
    for region, dropped in ((around, True), (left_40, False)):
        m = BEVAveragePrecision()
        m.update([dets], [squares(cars)], [region], P[None])
        r = {k: float(v) for k, v in m.compute().items()}
        assert same(r, ref) is dropped
        assert m.compute_result().dontcare[0] == int(dropped)
    # A true positive inside a DontCare region stays a true positive.
    car_dc = in_dontcare(torch.tensor([[19.0, -1.0, 21.0, 1.0]]), torch.tensor([0]), P[None], [around], (-1.7, 0.0), 0.5)
    assert car_dc.tolist() == [True]
    m = BEVAveragePrecision()
    m.update([props([hidden], [0.9])], [squares([hidden])], [around], P[None])
    assert float(m.compute()["AP/Car"]) == 1.0 and m.compute_result().dontcare[0] == 0
    with pytest.raises(DataError, match="lidar_to_image"):
        BEVAveragePrecision().update([dets], [squares(cars)], [around])


def test_bad_input_stops_with_a_clear_error():
    m = BEVAveragePrecision()
    with pytest.raises(DataError, match="proposal labels"):
        m.update([props([(1.0, 1.0, 1.0)], [0.5], [3])], [Boxes.empty()])
    with pytest.raises(DataError, match="target labels"):
        m.update([props([], [])], [squares([(1.0, 1.0, 1.0)], [-2])])
    with pytest.raises(DataError, match="frames"):
        m.update([props([], [])], [])
    with pytest.raises(DataError, match="non-finite"):
        m.update([props([(float("nan"), 1.0, 1.0)], [0.5])], [Boxes.empty()])
    with pytest.raises(ConfigError, match="iou_threshold"):
        BEVAveragePrecision(iou_threshold=0.0)


# --------------------------------------------------------------------------- random: independent references


def random_frames(seed: int, num_frames: int = 30, ignore: bool = True) -> list[dict]:
    """Random ground truth (3 classes and IGNORE) and detections: jittered copies, duplicates, clutter."""
    g = torch.Generator().manual_seed(seed)
    frames = []
    for _ in range(num_frames):
        n_gt = int(torch.randint(0, 8, (1,), generator=g))
        gxy = torch.rand(n_gt, 2, generator=g) * 40
        gside = 1 + 4 * torch.rand(n_gt, generator=g)
        glab = torch.randint(IGNORE if ignore else 0, 3, (n_gt,), generator=g)
        copies = torch.rand(n_gt, generator=g) < 0.8
        n_dup = int(copies.sum())
        jitter = torch.randn(n_dup, 2, generator=g) * 0.4
        n_fp = int(torch.randint(0, 10, (1,), generator=g))
        dxy = torch.cat([gxy[copies] + jitter, torch.rand(n_fp, 2, generator=g) * 40,
                         gxy[copies][: n_dup // 2] + 0.3])
        dside = torch.cat([gside[copies] * (0.8 + 0.4 * torch.rand(n_dup, generator=g)), 1 + 4 * torch.rand(n_fp, generator=g),
                           gside[copies][: n_dup // 2]])
        flip = torch.rand(n_dup, generator=g) < 0.15  # wrong class now and then
        dlab = torch.cat([torch.where(flip | (glab[copies] < 0), torch.randint(0, 3, (n_dup,), generator=g), glab[copies]),
                          torch.randint(0, 3, (n_fp,), generator=g), glab[copies][: n_dup // 2].clamp(min=0)])
        k = len(dside)
        frames.append(dict(
            det=torch.cat([dxy - dside[:, None] / 2, dxy + dside[:, None] / 2], dim=1),
            score=torch.rand(k, generator=g), label=dlab, dc=torch.rand(k, generator=g) < 0.1,
            gt=torch.cat([gxy - gside[:, None] / 2, gxy + gside[:, None] / 2], dim=1), gt_label=glab,
        ))
    return frames


def to_inputs(frames: list[dict]) -> tuple[list[Proposals], list[Boxes]]:
    ps, ts = [], []
    for f in frames:
        c, s = (f["det"][:, :2] + f["det"][:, 2:]) / 2, f["det"][:, 2] - f["det"][:, 0]
        ps.append(Proposals(c, s, f["score"], f["label"]))
        gc, gs = (f["gt"][:, :2] + f["gt"][:, 2:]) / 2, f["gt"][:, 2] - f["gt"][:, 0]
        ts.append(squares([(float(a), float(b), float(x)) for (a, b), x in zip(gc, gs)], f["gt_label"].tolist()))
    return ps, ts


def _iou(a: list[float], b: list[float]) -> float:
    w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - w * h
    return w * h / union if union > 0 else 0.0


def reference_ap(frames: list[dict], cls: int, points: list[float], thr: float = 0.5, use_dc: bool = True) -> float:
    """Straightforward loops: greedy matching by score per frame, then the interpolated precision."""
    ranked, num_gt = [], 0
    for f in frames:
        gts = [b for b, lab in zip(f["gt"].tolist(), f["gt_label"].tolist()) if lab == cls]
        ignored = [b for b, lab in zip(f["gt"].tolist(), f["gt_label"].tolist()) if lab == IGNORE]
        num_gt += len(gts)
        mine = [i for i in range(len(f["score"])) if int(f["label"][i]) == cls]
        mine.sort(key=lambda i: -float(f["score"][i]))
        taken = [False] * len(gts)
        for i in mine:
            d = f["det"][i].tolist()
            best, m = thr, -1
            for j, gbox in enumerate(gts):
                v = _iou(d, gbox)
                if not taken[j] and v >= best:
                    best, m = v, j
            if m >= 0:
                taken[m] = True
                ranked.append((float(f["score"][i]), True))
            elif any(_iou(d, b) >= thr for b in ignored) or (use_dc and bool(f["dc"][i])):
                continue
            else:
                ranked.append((float(f["score"][i]), False))
    if num_gt == 0:
        return float("nan")
    ranked.sort(key=lambda r: -r[0])
    tp = 0
    prec, rec = [], []
    for n, (_, hit) in enumerate(ranked, 1):
        tp += hit
        prec.append(tp / n)
        rec.append(tp / num_gt)
    total = 0.0
    for r in points:
        total += max([p for p, q in zip(prec, rec) if q >= r], default=0.0)
    return total / len(points)


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_detections_agree_with_a_loop_reference(mode, seed):
    frames = random_frames(seed)
    ps, ts = to_inputs(frames)
    m = BEVAveragePrecision(interpolation=mode)
    m.update(ps[:10], ts[:10])
    m.update(ps[10:], ts[10:])
    # DontCare flags come straight from the random draw (the projection is tested above).
    m.det_dontcare = [torch.cat([f["dc"] for f in frames]).long()]
    r = m.compute()
    points = recall_points(mode).tolist()
    expected = [reference_ap(frames, c, points) for c in range(3)]
    assert all(0 < e < 1 for e in expected)
    for c, name in enumerate(m.classes):
        assert float(r[f"AP/{name}"]) == pytest.approx(expected[c], abs=1e-9)
    assert float(r["mAP"]) == pytest.approx(sum(expected) / 3, abs=1e-9)
    res = m.compute_result()  # the draw exercises every kind of detection
    assert min(res.tp.sum(), res.fp.sum(), res.ignored.sum(), res.dontcare.sum()) > 0


def pycocotools_ap(ps: list[Proposals], ts: list[Boxes], classes: int = 3) -> tuple[list[float], float]:
    """AP@0.5 per class and its mean from pycocotools' COCOeval (torchmetrics' default backend)."""
    import contextlib
    import io

    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    def xywh(b: torch.Tensor) -> list[float]:
        x1, y1, x2, y2 = b.tolist()
        return [x1, y1, x2 - x1, y2 - y1]

    anns, dets = [], []
    for i, (p, t) in enumerate(zip(ps, ts)):
        for b, lab in zip(gt_regions(t).to(torch.float64), t.label.tolist()):
            w = xywh(b)
            anns.append(dict(id=len(anns) + 1, image_id=i + 1, category_id=lab + 1, bbox=w, area=w[2] * w[3], iscrowd=0))
        for b, s, lab in zip(p.bev_boxes.to(torch.float64), p.score.tolist(), p.label.tolist()):
            dets.append(dict(image_id=i + 1, category_id=lab + 1, bbox=xywh(b), score=s))
    with contextlib.redirect_stdout(io.StringIO()):
        gt = COCO()
        gt.dataset = dict(images=[dict(id=i + 1) for i in range(len(ps))], annotations=anns,
                          categories=[dict(id=c + 1) for c in range(classes)])
        gt.createIndex()
        ev = COCOeval(gt, gt.loadRes(dets), "bbox")
        ev.params.iouThrs = np.array([0.5])
        ev.evaluate()
        ev.accumulate()
    prec = ev.eval["precision"][0, :, :, 0, -1]  # [R, K] at area "all", maxDets 100
    per_class = [float(prec[:, k].mean()) if (prec[:, k] > -1).all() else float("nan") for k in range(classes)]
    valid = [a for a in per_class if not math.isnan(a)]
    return per_class, sum(valid) / len(valid)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_random_detections_agree_with_coco_101_point_ap(seed):
    """Exact agreement with pycocotools' COCOeval at IoU 0.5, which is what torchmetrics'
    ``MeanAveragePrecision(iou_thresholds=[0.5], class_metrics=True)`` reports."""
    pytest.importorskip("pycocotools")  # dev-only reference; not a dependency of ragno
    frames = random_frames(seed, ignore=False)
    ps, ts = to_inputs(frames)
    ours = BEVAveragePrecision(interpolation="r101")
    ours.update(ps, ts)
    r = ours.compute()
    per_class, mean = pycocotools_ap(ps, ts)
    assert all(0 < a < 1 for a in per_class)
    for c, name in enumerate(ours.classes):
        assert float(r[f"AP/{name}"]) == pytest.approx(per_class[c], abs=1e-12)
    assert float(r["mAP"]) == pytest.approx(mean, abs=1e-12)


def test_random_detections_agree_with_torchmetrics_mean_average_precision():
    pytest.importorskip("pycocotools")
    pytest.importorskip("torchvision")  # torchmetrics' MeanAveragePrecision needs it too
    from torchmetrics.detection import MeanAveragePrecision

    ps, ts = to_inputs(random_frames(11, ignore=False))
    ours = BEVAveragePrecision(interpolation="r101")
    ours.update(ps, ts)
    r = ours.compute()
    ref = MeanAveragePrecision(box_format="xyxy", iou_type="bbox", iou_thresholds=[0.5], class_metrics=True,
                               backend="pycocotools")
    ref.update([dict(boxes=p.bev_boxes, scores=p.score, labels=p.label) for p in ps],
               [dict(boxes=gt_regions(t), labels=t.label) for t in ts])
    out = ref.compute()
    per_class = dict(zip(out["classes"].tolist(), out["map_per_class"].tolist()))
    for c, name in enumerate(ours.classes):
        assert float(r[f"AP/{name}"]) == pytest.approx(per_class[c], abs=1e-6)
    assert float(r["mAP"]) == pytest.approx(float(out["map"]), abs=1e-6)


# ------------------------------------------------------------------------------------------- state sync


def test_merged_halves_equal_one_metric_on_everything():
    frames = random_frames(5)
    ps, ts = to_inputs(frames)
    whole = BEVAveragePrecision()
    whole.update(ps, ts)
    a, b = BEVAveragePrecision(), BEVAveragePrecision()
    a.update(ps[:13], ts[:13])
    b.update(ps[13:20], ts[13:20])
    b.update(ps[20:], ts[20:])
    a.merge_state(b)
    assert same({k: float(v) for k, v in a.compute().items()}, {k: float(v) for k, v in whole.compute().items()})


def test_merge_keeps_frames_apart():
    # Rank A saw a car and no detection; rank B a detection at the same place in another frame.
    car = squares([(10.0, 0.0, 4.0)])
    a, b = BEVAveragePrecision(), BEVAveragePrecision()
    a.update([props([], [])], [car])
    b.update([props([(10.0, 0.0, 4.0)], [0.9])], [Boxes.empty()])
    a.merge_state(b)
    assert float(a.compute()["AP/Car"]) == 0.0


def test_simulated_ddp_sync_with_an_idle_rank():
    """torchmetrics' own sync path over three 'ranks', one of which saw no batch."""
    from torchmetrics.utilities import dim_zero_cat

    frames = random_frames(7)
    ps, ts = to_inputs(frames)
    whole = BEVAveragePrecision()
    whole.update(ps, ts)
    ranks = [BEVAveragePrecision() for _ in range(3)]
    ranks[0].update(ps[:12], ts[:12])
    ranks[2].update(ps[12:], ts[12:])
    others = []
    for m in ranks[1:]:
        states = [getattr(m, a) for a in m._reductions]
        others.append(iter([dim_zero_cat(s) if len(s) else torch.tensor([], dtype=m.dtype) for s in states]))

    def gather(t, group=None):
        return [t] + [next(o) for o in others]

    ranks[0]._sync_dist(gather)
    assert same({k: float(v) for k, v in ranks[0].compute().items()}, {k: float(v) for k, v in whole.compute().items()})


# ------------------------------------------------------------------------------------------- real data


def test_real_kitti_labels(kitti_root: Path):
    """Every labelled KITTI frame: its own boxes as detections score 1 with its DontCare regions, and
    each unclipped object's label 2D box lies inside the projection of its square's cuboid."""
    from ragno.data.kitti import objects_to_boxes, parse_calib, parse_label_file

    labels = sorted((kitti_root / "training" / "label_2").glob("*.txt"))
    if not labels:
        pytest.skip(f"no KITTI labels under {kitti_root}")
    ps, ts, dcs, mats, checked = [], [], [], [], 0
    for path in labels:
        calib = parse_calib(kitti_root / "training" / "calib" / path.name)
        boxes, dontcare = objects_to_boxes(parse_label_file(path), calib)
        P = calib.lidar_to_image("image_2")
        keep = boxes.label >= 0
        cls = boxes.select(keep)
        ps.append(Proposals(cls.center[:, :2], cls.diagonal, torch.linspace(0.9, 0.1, len(cls)), cls.label))
        ts.append(boxes)
        dcs.append(dontcare)
        mats.append(P)
        whole = (boxes.truncated == 0) & torch.isfinite(boxes.box2d).all(dim=1)
        if bool(whole.any()):
            b = boxes.select(whole)
            region = gt_regions(b)
            z0 = float((b.center[:, 2] - b.size[:, 2] / 2).min())
            z1 = float((b.center[:, 2] + b.size[:, 2] / 2).max())
            proj, valid = projected_boxes(region, P.expand(len(b), 3, 4), (z0, z1))
            frac = torch.diagonal(inside_fraction(b.box2d, proj))
            assert bool(valid.all()), path
            assert bool((frac > 0.9).all()), (path, frac)
            checked += len(b)
    m = BEVAveragePrecision()
    m.update(ps, ts, dcs, torch.stack(mats))
    res = m.compute_result()
    has = res.num_gt > 0
    assert bool(has.any()) and torch.equal(res.ap[has], torch.ones(int(has.sum()), dtype=torch.float64))
    assert res.fp.sum() == 0 and res.dontcare.sum() == 0
    assert checked > 0


def test_benchmark_runs_and_reports():
    import io

    from rich.console import Console

    from ragno.bench.metric import print_report, run

    r = run(frames=30, proposals=5, batch_size=4, repeats=1, threads=1)
    assert r["frames"] == 30 and r["proposals"] == 5 and r["threads"] == 1
    assert r["total_s"] == pytest.approx(r["update_s"] + r["compute_s"])
    assert 0 <= r["result"]["mAP"] <= 1 and set(r["result"]) == {"AP/Car", "AP/Pedestrian", "AP/Cyclist", "mAP"}
    out = io.StringIO()
    print_report(r, Console(file=out, width=200))
    assert "30 frames x 5 proposals" in out.getvalue()
    with pytest.raises(ConfigError, match="frames"):
        run(frames=0)

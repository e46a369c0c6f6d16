"""nuScenes' detection measure (ragno.evaluation.nuscenes_det): hand cases, and random frames against a
plain transcription of the devkit's ``accumulate`` / ``calc_ap`` / ``calc_tp`` (one loop over the
detections of all frames in score order)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ragno.evaluation.nuscenes_det import DIST_THS, FrameBoxes, nuscenes_ap
from ragno.structures import IGNORE

CLASSES = ("Car", "Pedestrian")


def frame(rows, labels, scores=None) -> FrameBoxes:
    box = torch.tensor(rows, dtype=torch.float64).reshape(-1, 7)
    score = torch.ones(len(box)) if scores is None else torch.tensor(scores, dtype=torch.float64)
    return FrameBoxes(box, torch.tensor(labels, dtype=torch.long), score.double())


CAR = [10.0, 0.0, -1.0, 4.0, 1.8, 1.5, 0.3]


def test_perfect_detections_score_one_with_zero_errors():
    gt = [frame([CAR, [20, 5, -1, 0.8, 0.6, 1.7, 1.0]], [0, 1])]
    res = nuscenes_ap(gt, [frame([CAR, [20, 5, -1, 0.8, 0.6, 1.7, 1.0]], [0, 1], [0.9, 0.8])], CLASSES)
    assert torch.allclose(res.ap, torch.ones(2, 4, dtype=torch.float64))
    assert torch.allclose(res.errors, torch.zeros(2, 3, dtype=torch.float64), atol=1e-12)
    assert res.mAP == pytest.approx(1.0) and res.num_gt.tolist() == [1, 1]


def test_the_distance_thresholds_and_the_true_positive_errors():
    # 0.7 m off, 10 % longer, facing the other way: a miss at 0.5 m, a hit at 1, 2 and 4 m
    det = [[10.7, 0.0, -1.0, 4.4, 1.8, 1.5, 0.3 + math.pi]]
    res = nuscenes_ap([frame([CAR], [0])], [frame(det, [0], [0.5])], CLASSES)
    assert res.ap[0].tolist() == pytest.approx([0.0, 1.0, 1.0, 1.0])
    assert res.class_ap[0] == pytest.approx(0.75)
    ate, ase, aoe = res.errors[0].tolist()
    assert ate == pytest.approx(0.7) and ase == pytest.approx(1 - 4.0 / 4.4) and aoe == pytest.approx(math.pi)
    assert math.isnan(res.ap[1, 0]) and math.isnan(res.errors[1, 0])  # no pedestrian: NaN
    assert res.mean_error("ATE") == pytest.approx(0.7)
    assert res.mAP == pytest.approx(0.75)  # the class without ground truth stays out of the mean


def test_wrong_class_false_positives_and_recall_below_the_minimum():
    gt = [frame([CAR] + [[10.0 * i, 20.0, -1, 4, 1.8, 1.5, 0] for i in range(1, 10)], [0] * 10)]
    # one true car of ten (recall 0.1 = the minimum recall) and a pedestrian on another car: AP 0, errors 1
    det = [frame([CAR, [10.0, 20.0, -1, 0.8, 0.6, 1.7, 0]], [0, 1], [0.9, 0.8])]
    res = nuscenes_ap(gt, det, CLASSES)
    assert res.ap[0].tolist() == [0.0] * 4 and res.errors[0].tolist() == [1.0, 1.0, 1.0]
    assert res.num_det.tolist() == [1, 1]


def test_a_detection_near_an_ignore_box_is_neither_true_nor_false():
    gt = [frame([CAR, [30.0, 0, -1, 1.7, 0.6, 1.7, 0]], [0, IGNORE])]
    det = [frame([CAR, [30.2, 0, -1, 4, 1.8, 1.5, 0]], [0, 0], [0.6, 0.9])]  # the higher score on the IGNORE box
    res = nuscenes_ap(gt, det, CLASSES)
    assert res.ap[0].tolist() == pytest.approx([1.0] * 4) and int(res.ignored[0]) == 1
    without = nuscenes_ap([frame([CAR], [0])], det, CLASSES)
    assert float(without.ap[0, 0]) < 1.0  # a false positive ranked first


def test_frames_and_scores_are_checked():
    with pytest.raises(ValueError, match="frames"):
        nuscenes_ap([frame([CAR], [0])], [], CLASSES)
    with pytest.raises(ValueError, match="finite"):
        nuscenes_ap([frame([CAR], [0])], [frame([CAR], [0], [math.nan])], CLASSES)


def reference(gt, det, classes, dist_ths=DIST_THS):
    """The devkit's algorithm as written there: python lists, one global loop per class and threshold."""
    ap = np.full((len(classes), len(dist_ths)), np.nan)
    err = np.full((len(classes), 3), np.nan)
    rec_i = np.linspace(0, 1, 101)
    for c in range(len(classes)):
        gts = [(f, g.box[i].numpy()) for f, g in enumerate(gt) for i in range(len(g.label)) if int(g.label[i]) == c]
        igs = [(f, g.box[i].numpy()) for f, g in enumerate(gt) for i in range(len(g.label)) if int(g.label[i]) == IGNORE]
        preds = [(f, d.box[i].numpy(), float(d.score[i])) for f, d in enumerate(det) for i in range(len(d.label))
                 if int(d.label[i]) == c]  # fmt: skip
        npos = len(gts)
        if npos == 0:
            continue
        order = sorted(range(len(preds)), key=lambda i: -preds[i][2])  # python's sort is stable
        for t, th in enumerate(dist_ths):
            taken = set()
            tp, fp, conf, tpe = [], [], [], []
            for i in order:
                f, b, s = preds[i]
                best, bj = np.inf, None
                for j, (gf, gb) in enumerate(gts):
                    if gf == f and j not in taken:
                        dd = float(np.linalg.norm(b[:2] - gb[:2]))
                        if dd < best:
                            best, bj = dd, j
                if best < th:
                    taken.add(bj)
                    tp.append(1), fp.append(0), conf.append(s)
                    gb = gts[bj][1]
                    inter = np.prod(np.minimum(b[3:6], gb[3:6]))
                    yd = abs((b[6] - gb[6] + np.pi) % (2 * np.pi) - np.pi)
                    tpe.append((best, 1 - inter / (np.prod(b[3:6]) + np.prod(gb[3:6]) - inter), yd, s))
                elif any(gf == f and np.linalg.norm(b[:2] - gb[:2]) < th for gf, gb in igs):
                    continue
                else:
                    tp.append(0), fp.append(1), conf.append(s)
            if not tp:
                ap[c, t] = 0.0
                if th == 2.0:
                    err[c] = 1.0
                continue
            tpc, fpc = np.cumsum(tp).astype(float), np.cumsum(fp).astype(float)
            prec = np.interp(rec_i, tpc / npos, tpc / (tpc + fpc), right=0)
            confi = np.interp(rec_i, tpc / npos, np.array(conf), right=0)
            p = prec[11:] - 0.1
            p[p < 0] = 0
            ap[c, t] = np.mean(p) / 0.9
            if th == 2.0:
                nz = np.nonzero(confi)[0]
                last = nz[-1] if len(nz) else 0
                for k in range(3):
                    if last < 11 or not tpe:
                        err[c, k] = 1.0
                        continue
                    e = np.array([x[k] for x in tpe])
                    cm = np.cumsum(e) / np.arange(1, len(e) + 1)
                    at = np.interp(confi[::-1], np.array([x[3] for x in tpe])[::-1], cm[::-1])[::-1]
                    err[c, k] = np.mean(at[11 : last + 1])
    return ap, err


@pytest.mark.parametrize("seed", range(6))
def test_random_frames_equal_the_devkits_algorithm(seed):
    g = torch.Generator().manual_seed(seed)
    gt, det = [], []
    for _ in range(5):
        n = int(torch.randint(0, 8, (1,), generator=g))
        xy = torch.rand(n, 2, generator=g) * 30
        size = 0.5 + torch.rand(n, 3, generator=g) * 4
        box = torch.cat([xy, -torch.rand(n, 1, generator=g), size, (torch.rand(n, 1, generator=g) - 0.5) * 6], 1)
        label = torch.randint(-1, 2, (n,), generator=g)
        gt.append(FrameBoxes(box.double(), label, torch.ones(n, dtype=torch.float64)))
        # detections: jittered copies of most boxes (centres 0.6 m apart per axis, headings 1 rad), and clutter
        keep = torch.rand(n, generator=g) < 0.8
        k = int(keep.sum())
        noise = torch.cat([torch.randn(k, 2, generator=g) * 0.6, torch.zeros(k, 4), torch.randn(k, 1, generator=g)], 1)
        near = box[keep] + noise
        near[:, 3:6] *= 0.8 + 0.4 * torch.rand(len(near), 3, generator=g)
        m = int(torch.randint(0, 5, (1,), generator=g))
        far = torch.cat([torch.rand(m, 2, generator=g) * 30, torch.zeros(m, 1), torch.ones(m, 3), torch.zeros(m, 1)], 1)
        dbox = torch.cat([near, far])
        dlab = torch.cat([label[keep].clamp(min=0), torch.randint(0, 2, (m,), generator=g)])
        det.append(FrameBoxes(dbox.double(), dlab, torch.rand(len(dbox), generator=g).double()))
    res = nuscenes_ap(gt, det, CLASSES)
    ap, err = reference(gt, det, CLASSES)
    np.testing.assert_allclose(res.ap.numpy(), ap, atol=1e-9)
    np.testing.assert_allclose(res.errors.numpy(), err, atol=1e-9)


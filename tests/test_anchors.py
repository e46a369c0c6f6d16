"""Square anchors of the PointPillars baseline: hand-computed assignments (positive, negative,
ignored in between, each box's best anchor forced positive, IGNORE boxes), the encoding, and the
vectorised assignment against a slow reference loop."""

from __future__ import annotations

import math

import pytest
import torch

from ragno.data.grid import BEVGrid
from ragno.errors import ConfigError, DataError
from ragno.models.anchors import anchor_spec, assign, decode_squares, encode, grid_iou, make_anchors, square_boxes, square_iou
from ragno.structures import IGNORE, Boxes

# 8 x 8 m, output cells of 2 m: anchor centres at x, y in {1, 3, 5, 7}.
GRID = BEVGrid(x_range=(0.0, 8.0), y_range=(0.0, 8.0), cell=1.0, out_stride=2)
S2 = math.sqrt(2.0)
# Class 0 ("Big"): side 2 (w = l = sqrt 2), thresholds 0.6 / 0.45; class 1 ("Small"): side 1, 0.5 / 0.1.
ANCHORS = {
    "Big": {"size": [S2, S2], "matched": 0.6, "unmatched": 0.45},
    "Small": {"size": [S2 / 2, S2 / 2], "matched": 0.5, "unmatched": 0.1},
}


def _anchors():
    return make_anchors(GRID, anchor_spec(["Big", "Small"], ANCHORS))


def _boxes(rows: list[tuple[float, float, float, int]]) -> Boxes:
    """Boxes of centre (x, y), square side s (w = l = s / sqrt 2, so the diagonal is s), label."""
    t = torch.tensor([r[:3] for r in rows], dtype=torch.float32).reshape(-1, 3)
    size = torch.stack([t[:, 2] / S2, t[:, 2] / S2, torch.ones(len(rows))], dim=1)
    center = torch.cat([t[:, :2], torch.zeros(len(rows), 1)], dim=1)
    return Boxes.create(center, size, torch.zeros(len(rows)), torch.tensor([r[3] for r in rows], dtype=torch.long))


def _cell(x: float, y: float) -> int:
    """Anchor index (row-major [ix, iy]) of the anchor centred at (x, y)."""
    return int((x - 1) / 2) * 4 + int((y - 1) / 2)


def test_default_anchors_are_the_diagonals_of_the_original_prior_boxes() -> None:
    spec = anchor_spec(["Car", "Pedestrian", "Cyclist"])
    assert [round(s, 2) for s, _, _ in spec] == [4.22, 1.0, 1.86]
    assert [(t1, t0) for _, t1, t0 in spec] == [(0.6, 0.45), (0.5, 0.35), (0.5, 0.35)]
    with pytest.raises(ConfigError, match="no default anchor for class 'Truck'"):
        anchor_spec(["Car", "Truck"])
    with pytest.raises(ConfigError, match="thresholds"):
        anchor_spec(["Big"], {"Big": {"size": [1, 1], "matched": 0.3, "unmatched": 0.5}})


def test_hand_computed_ious() -> None:
    a = _anchors()
    assert a.x.tolist() == [1.0, 3.0, 5.0, 7.0] and a.sides.tolist() == pytest.approx([2.0, 1.0])
    # A side-2 square at (1.5, 1): with the anchor at (1, 1) overlap 1.5 x 2 = 3, union 4 + 4 - 3 = 5.
    gt = square_boxes(torch.tensor([[1.5, 1.0]]), torch.tensor([2.0]))
    iou = square_iou(a.boxes()[0], gt)[:, 0]
    assert float(iou[_cell(1, 1)]) == pytest.approx(3 / 5)
    assert float(iou[_cell(3, 1)]) == pytest.approx(0.5 * 2 / (8 - 1))  # overlap 0.5 x 2
    assert float(iou[_cell(5, 1)]) == 0.0
    # The separable grid IoU is the same computation.
    g = grid_iou(a, torch.tensor([[[1.5, 1.0]], [[1.5, 1.0]]])[None], torch.tensor([[[2.0], [2.0]]]))
    torch.testing.assert_close(g[0, 0, :, 0], iou)


def test_positive_negative_ignored_and_forced_by_hand() -> None:
    a = _anchors()
    boxes = _boxes([
        (1.5, 1.0, 2.0, 0),  # Big: anchor (1, 1) IoU 0.6 -> positive; (3, 1) 1/7 -> negative
        (5.0, 5.6, 2.0, 0),  # Big: best anchor (5, 5) IoU 2.8 / 5.2 = 0.538 < 0.6 -> forced positive
        (5.6, 1.0, 1.0, 1),  # Small: anchor (5, 1) overlap 0.4 x 1 -> 0.4 / 1.6 = 0.25: in between but its best -> forced
        (3.0, 7.0, 2.0, IGNORE),  # an IGNORE box on the Big anchor (3, 7): IoU 1 -> not a negative
    ])
    t = assign(a, [boxes])
    pos, neg = t.positive[0], t.negative[0]  # [A, N]
    big_pos = {i for i in range(16) if pos[0, i]}
    assert big_pos == {_cell(1, 1), _cell(5, 5)}
    assert bool(neg[0, _cell(3, 1)]) and bool(neg[0, _cell(7, 7)])
    # (5, 7) vs the box at (5, 5.6): overlap 2 x 0.6 = 1.2, union 6.8 -> 0.176 < 0.45: negative.
    assert bool(neg[0, _cell(5, 7)])
    # The IGNORE box: its anchor is neither positive nor negative; the Small anchor there too (IoU 0.25 >= 0.1).
    assert not bool(pos[0, _cell(3, 7)]) and not bool(neg[0, _cell(3, 7)])
    assert not bool(neg[1, _cell(3, 7)])
    # Small anchors: only the forced one is positive; a Big box makes no Small anchor positive.
    assert {i for i in range(16) if pos[1, i]} == {_cell(5, 1)}
    # Small anchor (1, 1) has IoU 0 with the Small box: negative although a Big box covers it.
    assert bool(neg[1, _cell(1, 1)])
    # Regression towards the matched box: (dx, dy, ds) = (0.5 / (2 sqrt 2), 0, log(2 / 2)).
    torch.testing.assert_close(t.regression[0, 0, _cell(1, 1)], torch.tensor([0.5 / (2 * S2), 0.0, 0.0]))
    torch.testing.assert_close(t.regression[0, 1, _cell(5, 1)], torch.tensor([0.6 / S2, 0.0, 0.0]))
    assert float(t.regression[0][~pos].abs().sum()) == 0.0


def test_in_between_anchor_is_ignored() -> None:
    # One class of side-2 anchors with thresholds 0.5 / 0.1. A side-2 square at (4.4, 5): anchor
    # (5, 5) overlaps it 1.4 x 2 -> 2.8 / 5.2 = 0.538 (positive); anchor (3, 5) 0.6 x 2 -> 1.2 / 6.8
    # = 0.176, between the thresholds and not the box's best: ignored; anchor (1, 5): 0 -> negative.
    a = make_anchors(GRID, anchor_spec(["Mid"], {"Mid": {"size": [S2, S2], "matched": 0.5, "unmatched": 0.1}}))
    t = assign(a, [_boxes([(4.4, 5.0, 2.0, 0)])])
    pos, neg = t.positive[0, 0], t.negative[0, 0]
    assert {i for i in range(16) if pos[i]} == {_cell(5, 5)}
    assert not bool(pos[_cell(3, 5)]) and not bool(neg[_cell(3, 5)])
    assert bool(neg[_cell(1, 5)]) and bool(neg[_cell(5, 7)])
    assert int((~pos & ~neg).sum()) == 1


def test_no_boxes_makes_every_anchor_negative() -> None:
    a = _anchors()
    t = assign(a, [Boxes.empty(), _boxes([(3.0, 3.0, 2.0, IGNORE)])])
    assert int(t.num_positive) == 0
    assert bool(t.negative[0].all())
    assert not bool(t.negative[1, 0, _cell(3, 3)]) and int((~t.negative[1]).sum()) >= 1
    with pytest.raises(DataError, match="box labels"):
        assign(a, [_boxes([(1.0, 1.0, 1.0, 5)])])


def test_encode_decode_round_trip() -> None:
    g_c, g_s = torch.tensor([[3.3, -1.2]]), torch.tensor([1.7])
    a_c, a_s = torch.tensor([[3.0, -1.0]]), torch.tensor([1.86])
    d = encode(g_c, g_s, a_c, a_s)
    torch.testing.assert_close(d[0], torch.tensor([0.3 / (1.86 * S2), -0.2 / (1.86 * S2), math.log(1.7 / 1.86)]))
    c, s = decode_squares(d, a_c, a_s)
    torch.testing.assert_close(c, g_c)
    torch.testing.assert_close(s, g_s)


def _reference(anchors, boxes: Boxes):
    """Slow loop over anchors and boxes (the assignment rules written out, for the test only)."""
    A, (nx, ny) = anchors.num_types, anchors.shape
    pos = torch.zeros(A, nx * ny, dtype=torch.bool)
    neg = torch.zeros(A, nx * ny, dtype=torch.bool)
    reg = torch.zeros(A, nx * ny, 3)
    centers = anchors.centers()
    for a in range(A):
        sa = float(anchors.sides[a])
        ious = torch.zeros(nx * ny, len(boxes))
        for n in range(nx * ny):
            ab = square_boxes(centers[n][None], torch.tensor([sa]))
            for g in range(len(boxes)):
                gb = square_boxes(boxes.center[g, :2][None], boxes.diagonal[g][None])
                ious[n, g] = square_iou(ab, gb)[0, 0]
        own = boxes.label == a
        ign = boxes.label == IGNORE
        for n in range(nx * ny):
            cand = [(float(ious[n, g]), g) for g in range(len(boxes)) if own[g]]
            best, arg = max(cand, key=lambda t: (t[0], -t[1])) if cand else (0.0, -1)
            forced = any(own[g] and float(ious[:, g].max()) > 0 and float(ious[n, g]) == float(ious[:, g].max()) for g in range(len(boxes)))
            p = best >= float(anchors.matched[a]) or forced
            near_ign = max([float(ious[n, g]) for g in range(len(boxes)) if ign[g]], default=0.0)
            pos[a, n] = p
            neg[a, n] = (best < float(anchors.unmatched[a])) and not p and not near_ign >= float(anchors.unmatched[a])
            if p:
                reg[a, n] = encode(boxes.center[arg, :2], boxes.diagonal[arg], centers[n], torch.tensor(sa))
    return pos, neg, reg


def test_vectorised_assignment_matches_a_reference_loop() -> None:
    gen = torch.Generator().manual_seed(3)
    a = _anchors()
    samples = []
    for n in (5, 0, 8):
        xy = torch.rand(n, 2, generator=gen) * 8
        side = 0.5 + torch.rand(n, generator=gen) * 2.5
        label = torch.randint(-1, 2, (n,), generator=gen)
        samples.append(_boxes([(float(x), float(y), float(s), int(lab)) for (x, y), s, lab in zip(xy, side, label)]))
    t = assign(a, samples)
    for b, boxes in enumerate(samples):
        pos, neg, reg = _reference(a, boxes)
        assert torch.equal(t.positive[b], pos), b
        assert torch.equal(t.negative[b], neg), b
        torch.testing.assert_close(t.regression[b], reg, atol=1e-5, rtol=1e-5)
    assert int(t.num_positive) > 0

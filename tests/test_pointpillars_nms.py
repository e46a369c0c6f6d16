"""Exact greedy NMS of axis-aligned boxes (``ragno.models.nms``): a hand-worked chain, labels,
padding, and random sets against the classic loop over boxes (written here, for the test only)."""

from __future__ import annotations

import pytest
import torch

from ragno.models.nms import nms, pairwise_iou


def _greedy(boxes: torch.Tensor, scores: torch.Tensor, thr: float, labels: torch.Tensor | None = None) -> torch.Tensor:
    """The classic NMS loop: visit by decreasing score (stable), keep unless a kept box overlaps > thr."""
    order = torch.sort(scores, descending=True, stable=True).indices.tolist()
    iou = pairwise_iou(boxes)
    kept: list[int] = []
    for j in order:
        if all(float(iou[i, j]) <= thr or (labels is not None and int(labels[i]) != int(labels[j])) for i in kept):
            kept.append(j)
    keep = torch.zeros(len(scores), dtype=torch.bool)
    keep[kept] = True
    return keep


def test_hand_worked_chain() -> None:
    # A (0.9) and B (0.8): overlap 1.5 x 2 = 3 of union 5 -> IoU 0.6 > 0.5: B suppressed.
    # C (0.7) overlaps B by 0.6 (would be suppressed by B) but A only by 2 / 6 = 1/3:
    # greedy NMS keeps C because B is gone (a one-shot "suppressed by any better box" would drop it).
    boxes = torch.tensor([[[0.0, 0.0, 2.0, 2.0], [0.5, 0.0, 2.5, 2.0], [1.0, 0.0, 3.0, 2.0], [10.0, 10.0, 11.0, 11.0]]])
    scores = torch.tensor([[0.9, 0.8, 0.7, 0.1]])
    iou = pairwise_iou(boxes[0])
    assert float(iou[0, 1]) == pytest.approx(0.6) and float(iou[1, 2]) == pytest.approx(0.6)
    assert float(iou[0, 2]) == pytest.approx(1 / 3)
    assert nms(boxes, scores, 0.5)[0].tolist() == [True, False, True, True]
    assert nms(boxes, scores, 0.7)[0].tolist() == [True, True, True, True]
    # IoU exactly at the threshold does not suppress (strictly greater): inside box, 2 / 4 = 0.5.
    pair = torch.tensor([[[0.0, 0.0, 2.0, 2.0], [0.0, 0.0, 2.0, 1.0]]])
    assert nms(pair, torch.tensor([[0.9, 0.8]]), 0.5)[0].tolist() == [True, True]
    assert nms(pair, torch.tensor([[0.9, 0.8]]), 0.49)[0].tolist() == [True, False]
    # The order comes from the scores, not the input order.
    perm = torch.tensor([2, 3, 0, 1])
    assert nms(boxes[:, perm], scores[:, perm], 0.5)[0].tolist() == [True, True, True, False]


def test_labels_and_padding() -> None:
    boxes = torch.tensor([[[0.0, 0.0, 2.0, 2.0], [0.0, 0.0, 2.0, 2.0], [0.1, 0.0, 2.1, 2.0]]])
    scores = torch.tensor([[0.5, 0.9, 0.7]])
    assert nms(boxes, scores, 0.5)[0].tolist() == [False, True, False]
    labels = torch.tensor([[0, 1, 0]])
    assert nms(boxes, scores, 0.5, labels=labels)[0].tolist() == [False, True, True]  # box 2 beats box 0 in class 0
    valid = torch.tensor([[True, False, True]])
    assert nms(boxes, scores, 0.5, valid=valid)[0].tolist() == [False, False, True]  # padding neither kept nor suppressing
    assert nms(torch.zeros(2, 0, 4), torch.zeros(2, 0), 0.5).shape == (2, 0)


def test_random_sets_match_the_classic_loop() -> None:
    gen = torch.Generator().manual_seed(0)
    B, N = 4, 120
    xy = torch.rand(B, N, 2, generator=gen) * 10
    side = 0.5 + torch.rand(B, N, generator=gen) * 3
    boxes = torch.cat([xy - side[..., None] / 2, xy + side[..., None] / 2], dim=2)
    scores = torch.rand(B, N, generator=gen)
    scores[:, :10] = 0.5  # ties go to the lower index
    labels = torch.randint(0, 3, (B, N), generator=gen)
    for thr in (0.1, 0.3, 0.5, 0.7):
        keep = nms(boxes, scores, thr)
        keep_l = nms(boxes, scores, thr, labels=labels)
        for b in range(B):
            assert torch.equal(keep[b], _greedy(boxes[b], scores[b], thr)), (thr, b)
            assert torch.equal(keep_l[b], _greedy(boxes[b], scores[b], thr, labels[b])), (thr, b)

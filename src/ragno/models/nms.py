"""Non-maximum suppression of axis-aligned BEV boxes, exact greedy and vectorised.

Greedy NMS visits boxes by decreasing score and keeps a box unless a box kept before it overlaps it
by more than the threshold. Written as a recurrence over the sorted boxes,

    keep[j] = not any(keep[i] and S[i, j] for i < j),    S[i, j] = IoU(i, j) > threshold,

it has exactly one solution (``keep[0]`` is fixed, then each ``keep[j]`` by the ones before it), and
that solution is the only fixed point of ``k -> not any_i(k[i] and S[i, j])`` restricted to i < j.
``nms`` iterates that map from "keep everything" on the whole [N, N] matrix at once until it stops
changing: after t rounds every box of index < t is final, and in practice a handful of rounds
settle it, because a round only has to be repeated along chains of boxes that suppress each other
(a suppresses b, b would have suppressed c, ...). The result is the same set of boxes as the
classic loop over boxes, with no Python loop over boxes: the rounds are the only loop.

Boxes of different labels never suppress each other (class-aware NMS) when ``labels`` is given.
"""

from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor


def pairwise_iou(boxes: Tensor) -> Tensor:
    """IoU of every pair of axis-aligned boxes.

    Args:
        boxes (Tensor[..., N, 4]): (x_min, y_min, x_max, y_max).

    Returns:
        Tensor[..., N, N], 0 where the union is empty.
    """
    a, b = boxes[..., :, None, :], boxes[..., None, :, :]
    w = (torch.minimum(a[..., 2], b[..., 2]) - torch.maximum(a[..., 0], b[..., 0])).clamp(min=0)
    h = (torch.minimum(a[..., 3], b[..., 3]) - torch.maximum(a[..., 1], b[..., 1])).clamp(min=0)
    inter = w * h
    area = (boxes[..., 2] - boxes[..., 0]).clamp(min=0) * (boxes[..., 3] - boxes[..., 1]).clamp(min=0)
    union = area[..., :, None] + area[..., None, :] - inter
    return torch.where(union > 0, inter / union.clamp(min=torch.finfo(union.dtype).tiny), torch.zeros_like(inter))


def nms(
    boxes: Tensor,
    scores: Tensor,
    iou_threshold: float,
    valid: Tensor | None = None,
    labels: Tensor | None = None,
    max_rounds: int | None = None,
    iou_fn: Callable[[Tensor], Tensor] | None = None,
) -> Tensor:
    """Exact greedy NMS of a batch of box sets (module docstring).

    Args:
        boxes (Tensor[B, N, 4]): (x_min, y_min, x_max, y_max) per set, any order; with ``iou_fn``
            Tensor[B, N, D], any box code ``iou_fn`` reads.
        scores (Tensor[B, N]): higher first; equal scores go to the lower index (a stable sort).
        iou_threshold: a box is suppressed by a kept, higher-scored box whose IoU with it is
            strictly greater than this.
        valid (Tensor[B, N], bool): padding rows (False) are neither kept nor suppress anything.
        labels (Tensor[B, N], long): boxes of different labels do not suppress each other.
        max_rounds: stop after this many rounds (None: until the fixed point, at most N rounds).
        iou_fn: Tensor[B, N, D] -> Tensor[B, N, N], the IoU of every pair of a set (default:
            ``pairwise_iou`` of axis-aligned boxes; rotated boxes: ``pointpillars_rot.rotated_nms``).

    Returns:
        keep (Tensor[B, N], bool), in the input order.
    """
    B, N = scores.shape
    width = 4 if iou_fn is None else boxes.shape[-1]
    if boxes.shape != (B, N, width):
        raise ValueError(f"nms: boxes must be [B, N, {width}] for scores [B, N] = {(B, N)}, got {tuple(boxes.shape)}")
    if valid is None:
        valid = torch.ones(B, N, dtype=torch.bool, device=scores.device)
    if N == 0:
        return valid.clone()
    # Sort by decreasing score, padding last; equal scores keep their input order.
    key = torch.where(valid, scores.float(), torch.full_like(scores, -float("inf"), dtype=torch.float32))
    order = torch.sort(key, dim=1, descending=True, stable=True).indices  # [B, N]
    sb = boxes.gather(1, order[..., None].expand(B, N, width))
    sv = valid.gather(1, order)
    sup = (pairwise_iou if iou_fn is None else iou_fn)(sb.float()) > float(iou_threshold)  # [B, N, N]: i would suppress j
    if labels is not None:
        sl = labels.gather(1, order)
        sup &= sl[:, :, None] == sl[:, None, :]
    sup &= torch.ones(N, N, dtype=torch.bool, device=sup.device).triu(diagonal=1)  # only i < j
    sup &= sv[:, :, None]
    keep = sv.clone()
    rounds = N if max_rounds is None else int(max_rounds)
    for _ in range(rounds):
        # keep[j] = no kept i < j suppresses j; a batched matrix-vector "or-and" product.
        new = sv & ~(sup & keep[:, :, None]).any(dim=1)
        if torch.equal(new, keep):
            break
        keep = new
    out = torch.zeros_like(keep)
    return out.scatter_(1, order, keep)

"""The BEV branch's two heads: classification and regression, both FPN heads (PAPER.md "Network")."""

from __future__ import annotations

import math
from typing import Sequence

from ragno.models.fpn import FPNHead
from ragno.models.merge import MergeFn

#: Prior probability of an object at a cell when training starts (RetinaNet, CenterNet).
PRIOR = 0.01


def prior_bias(prior: float = PRIOR) -> float:
    """Logit whose sigmoid is ``prior``: -log((1 - prior) / prior), -4.595 for 0.01."""
    if not 0.0 < prior < 1.0:
        raise ValueError(f"prior must be in (0, 1), got {prior}")
    return -math.log((1.0 - prior) / prior)


class ClassificationHead(FPNHead):
    """Per-class heatmap logits (sigmoid gives the score): [out16, out8, out4] -> Tensor[B, num_classes, H4, W4].

    The final convolutions start at bias ``prior_bias(prior)`` so that every cell starts at score
    ``prior``: with a focal loss summed over all cells, a 0.5 start would swamp the first steps.
    """

    def __init__(
        self, in_channels: Sequence[int], num_classes: int = 3, hidden: int = 64, merge: str | MergeFn = "softmax", prior: float = PRIOR
    ) -> None:
        super().__init__(in_channels, num_classes, hidden, merge, prior_bias=prior_bias(prior))
        self.num_classes = num_classes


class RegressionHead(FPNHead):
    """(dx, dy, s) in metres at every cell: [out16, out8, out4] -> Tensor[B, 3, H4, W4].

    dx = x_cell - x, dy = y_cell - y (object centre relative to the cell centre), s = the side of
    the proposal square; raw values, no activation.
    """

    def __init__(self, in_channels: Sequence[int], hidden: int = 64, merge: str | MergeFn = "softmax") -> None:
        super().__init__(in_channels, 3, hidden, merge)

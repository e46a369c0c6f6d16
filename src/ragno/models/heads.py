"""The BEV branch's two heads: classification and regression, both FPN heads (PAPER.md "Network")."""

from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import Tensor, nn

from ragno.errors import ConfigError
from ragno.models.fpn import FPNHead
from ragno.models.merge import MergeFn

#: Prior probability of an object at a cell when training starts (RetinaNet, CenterNet).
PRIOR = 0.01


def prior_bias(prior: float = PRIOR) -> float:
    """Logit whose sigmoid is ``prior``: -log((1 - prior) / prior), -4.595 for 0.01."""
    if not 0.0 < prior < 1.0:
        raise ConfigError(f"net.prior (the starting score) must be in (0, 1), got {prior}")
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


#: How the regression head's third channel encodes the side s: "linear" (s itself, the paper) or
#: "log" (log s, exponentiated after the merge: CenterPoint's log sizes, one scale for every class).
SIZE_CODES = ("linear", "log")
#: Largest log-side the "log" code exponentiates (e^6 = 403 m): a bound against overflow only.
MAX_LOG_SIDE = 6.0


class RegressionHead(FPNHead):
    """(dx, dy, s) in metres at every cell: [out16, out8, out4] -> Tensor[B, 3, H4, W4].

    dx = x_cell - x, dy = y_cell - y (object centre relative to the cell centre), s = the side of
    the proposal square. ``size="linear"`` (the paper): raw values, no activation. ``size="log"``:
    the third channel is log s, merged over scales like the others and then exponentiated, so that
    the output is still s in metres but its error is relative (a pedestrian's 1 m and a car's 4 m
    are learned on one scale).

    Every scale's last convolution starts with weights N(0, 0.01) and bias (0, 0, ``init_side``)
    (log(``init_side``) under ``size="log"``), so that the merged output starts near dx = dy = 0 and
    s = ``init_side`` at every cell, whatever the scale of the pyramid (decision, as the
    classification head's prior; ``init_output(legacy=True)``: PyTorch's default weights, which started
    s anywhere from 0 to ~90 m on the legacy pyramid and the regression loss at ~4).
    """

    def __init__(
        self,
        in_channels: Sequence[int],
        hidden: int = 64,
        merge: str | MergeFn = "softmax",
        size: str = "linear",
        init_side: float = 2.0,
    ) -> None:
        super().__init__(in_channels, 3, hidden, merge)
        if size not in SIZE_CODES:
            raise ConfigError(f"net.size must be one of {', '.join(SIZE_CODES)}, got {size!r}")
        self.size = size
        if init_side <= 0:
            raise ConfigError(f"net.init_side must be > 0 m, got {init_side}")
        self.init_side = float(init_side)
        self.init_output()

    def init_output(self, legacy: bool = False) -> None:
        """(Re-)initialise every scale's last convolution (class docstring); ``legacy``: PyTorch's
        default weights and bias, with only the log code's side bias set (ragno before the learning study)."""
        side = math.log(self.init_side) if self.size == "log" else self.init_side
        for branch in self.branches:
            last = branch[-1]
            if legacy:
                last.reset_parameters()
                if self.size == "log":
                    nn.init.constant_(last.bias[2], side)
                continue
            nn.init.normal_(last.weight, std=0.01)
            with torch.no_grad():
                last.bias.copy_(last.bias.new_tensor([0.0, 0.0, side]))

    def forward(self, pyramid: Sequence[Tensor]) -> Tensor:
        return self.finish(super().forward(pyramid))

    def finish(self, merged: Tensor) -> Tensor:
        """The merged map in metres: the side exponentiated under ``size="log"``, else unchanged."""
        if self.size == "linear":
            return merged
        return torch.cat([merged[:, :2], merged[:, 2:].clamp(max=MAX_LOG_SIDE).exp()], dim=1)

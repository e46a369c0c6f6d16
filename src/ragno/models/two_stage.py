"""R-AGNO-RPN with a second stage: proposals in, oriented 3D boxes out (``refine=points``).

    Batch --RPN--> heatmaps + (dx, dy, s), BEV pyramid --decode top K--> squares
          --(training: + jittered squares of the ground truth)--> RoIs
          --PointRefiner(points, RoIs, BEV context)--> boxes (x, y, z, l, w, h, yaw) + confidence

The RPN trains with its own loss as before; the stage's loss (``refine.RefineLoss``) is added with
weight ``weight``. The RoIs are decoded from the RPN's output without gradient (the stage does not
move the proposals' positions by backpropagation, as in every two-stage detector), and the BEV context
is the RPN's finest pyramid level, sampled bilinearly at each RoI's centre: through it the stage's
loss reaches the RPN's features too, unless the RPN is frozen (``freeze=[rpn]``, on a trained RPN
loaded with ``init=``).

``decode`` (called by ``RPNModule.propose``) returns the refined boxes as ``Proposals`` whose square
is the box's BEV square (side = its diagonal, the paper's measure) and which carry the box itself
(``Proposals.box``), by decreasing final score.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from ragno.data.grid import BEVGrid
from ragno.models.decode import Proposals, decode
from ragno.models.refine import PointRefiner, RefineLoss, RefineLosses, RefineOutput, RoIs, jitter_rois
from ragno.models.rpn import RPNOutput
from ragno.structures import Batch


@dataclass(frozen=True)
class TwoStageOutput:
    """The RPN's raw output and the stage's."""

    rpn: RPNOutput
    refine: RefineOutput


def sample_bev(features: Tensor, grid: BEVGrid, center: Tensor, sample: Tensor) -> Tensor:
    """Bilinear samples of an output-grid map ``features`` (Tensor[B, C, NXo, NYo]) at LiDAR points
    ``center`` (Tensor[R, 2]) of samples ``sample`` (Tensor[R] long): Tensor[R, C] (edge cells repeat)."""
    B, C, H, W = features.shape
    fx = (center[:, 0] - grid.x_range[0]) / grid.out_cell - 0.5
    fy = (center[:, 1] - grid.y_range[0]) / grid.out_cell - 0.5
    x0, y0 = fx.floor(), fy.floor()
    wx, wy = (fx - x0)[:, None], (fy - y0)[:, None]
    m = features.permute(0, 2, 3, 1)

    def at(ix: Tensor, iy: Tensor) -> Tensor:
        return m[sample, ix.long().clamp(0, H - 1), iy.long().clamp(0, W - 1)]

    return ((1 - wx) * (1 - wy) * at(x0, y0) + wx * (1 - wy) * at(x0 + 1, y0)
            + (1 - wx) * wy * at(x0, y0 + 1) + wx * wy * at(x0 + 1, y0 + 1))  # fmt: skip


def rois_of(proposals: list[Proposals]) -> RoIs:
    """Every sample's proposals as one ``RoIs``."""
    dev = proposals[0].center.device
    counts = torch.tensor([len(p) for p in proposals], device=dev)
    return RoIs(
        torch.cat([p.center for p in proposals]).float(),
        torch.cat([p.side for p in proposals]).float(),
        torch.cat([p.score for p in proposals]).float(),
        torch.cat([p.label for p in proposals]),
        torch.repeat_interleave(torch.arange(len(proposals), device=dev), counts),
    )


class TwoStage(nn.Module):
    """An RPN (``RAGNORPN``: ``pyramid(batch)`` and ``heads(pyramid)``) and a ``PointRefiner``.

    Args:
        rpn: the first stage.
        refiner: the second; its ``context_channels`` must be the pyramid's channels (or 0).
        grid: the BEV grid of the RPN's output.
        top_k: proposals per sample the stage refines (the RPN's ``top_k``).
        jitter: training RoIs added per ground-truth class box (``refine.jitter_rois``).
    """

    def __init__(self, rpn: nn.Module, refiner: PointRefiner, grid: BEVGrid, top_k: int = 40, jitter: int = 4) -> None:
        super().__init__()
        for attr in ("pyramid", "heads"):
            if not callable(getattr(rpn, attr, None)):
                raise TypeError(f"refine needs an RPN with pyramid(batch) and heads(pyramid) (RAGNORPN); {type(rpn).__name__} "
                                f"has no {attr}")  # fmt: skip
        self.rpn, self.refiner, self.grid = rpn, refiner, grid
        self.top_k, self.jitter = int(top_k), int(jitter)

    def grad_components(self) -> dict[str, list[nn.Parameter]]:
        """The RPN's components (``RAGNORPN.grad_components``), all of it as ``rpn`` (for
        ``freeze=[rpn]``), and the stage as ``refine``."""
        own = getattr(self.rpn, "grad_components", None)
        parts = dict(own()) if callable(own) else {}
        return {**parts, "rpn": list(self.rpn.parameters()), "refine": list(self.refiner.parameters())}

    def forward(self, batch: Batch) -> TwoStageOutput:
        if batch.points is None or batch.point_sample is None:
            raise ValueError("refine needs the batch's points (Batch.points): collate them with ragno.data.collate")
        pyramid = self.rpn.pyramid(batch)
        out = self.rpn.heads(pyramid)
        with torch.no_grad():
            rois = rois_of(decode(out.heatmap.detach().float(), out.regression.detach().float(), self.grid, top_k=self.top_k))
        if self.training and self.jitter > 0:
            rois = RoIs.cat([rois, jitter_rois(batch.boxes, self.jitter)])
        context = None
        if self.refiner.context_channels:
            context = sample_bev(pyramid[-1], self.grid, rois.center, rois.sample)
        return TwoStageOutput(out, self.refiner(batch.points, batch.point_sample, rois, context))

    def decode(self, out: TwoStageOutput, grid: BEVGrid, top_k: int | None = None) -> list[Proposals]:
        """The refined boxes of each sample (module docstring), at most ``top_k``, by decreasing score."""
        r = out.refine
        center, size, yaw = self.refiner.decode(r)
        score = self.refiner.score(r)
        side = torch.hypot(size[:, 0], size[:, 1])
        num = int(out.rpn.heatmap.shape[0])
        result = []
        for b in range(num):  # per sample: a handful of rows each
            idx = (r.rois.sample == b).nonzero().squeeze(1)
            idx = idx[score[idx].argsort(descending=True)]
            if top_k is not None:
                idx = idx[:top_k]
            box = torch.cat([center[idx], size[idx], yaw[idx, None]], dim=1)
            result.append(Proposals(center[idx, :2], side[idx], score[idx], r.rois.label[idx], box=box))
        return result


@dataclass(frozen=True)
class TwoStageLosses:
    """The RPN's loss terms (``cls``, ``reg``), the stage's (``refine``) and their sum ``total``."""

    total: Tensor
    cls: Tensor
    reg: Tensor
    refine: RefineLosses


class TwoStageLoss(nn.Module):
    """The RPN's loss plus ``weight`` times the stage's (``refine.RefineLoss``)."""

    def __init__(self, rpn_loss: nn.Module, refiner: PointRefiner, refine_loss: RefineLoss | None = None, weight: float = 1.0) -> None:
        super().__init__()
        self.rpn_loss, self.refine_loss = rpn_loss, refine_loss if refine_loss is not None else RefineLoss()
        self.weight = float(weight)
        self._refiner = [refiner]  # not a submodule: its parameters belong to the network

    def forward(self, out: TwoStageOutput, batch: Batch) -> TwoStageLosses:
        first = self.rpn_loss(out.rpn, batch)
        second = self.refine_loss(self._refiner[0], out.refine, batch.boxes)
        return TwoStageLosses(first.total + self.weight * second.total, first.cls, first.reg, second)

"""Proposals from the raw predictions (PAPER.md "Inference and evaluation", decision on squares).

A proposal is a 3x3 local maximum of a class heatmap among the top K scores; its region is the
axis-aligned square of side s centred at (x_cell - dx, y_cell - dy), where (x_cell, y_cell) is the
output cell's centre (``BEVGrid.cell_center(..., out=True)``) and (dx, dy, s) the regression there.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from ragno.data.grid import BEVGrid
from ragno.errors import ConfigError, DataError


@dataclass(frozen=True)
class Proposals:
    """Proposals of one sample, by decreasing score.

    Attributes:
        center (Tensor[K, 2]): square centre (x, y), LiDAR frame (m).
        side (Tensor[K]): square side s (m, >= 0).
        score (Tensor[K]): sigmoid of the heatmap logit, in (0, 1).
        label (Tensor[K], long): class index (heatmap channel).
        box (Tensor[K, 7] | None): a second stage's oriented box (x, y, z, l, w, h, yaw) of each
            proposal (``ragno.models.two_stage``), whose BEV square ``center`` / ``side`` are; None
            for the RPN's squares.
    """

    center: Tensor
    side: Tensor
    score: Tensor
    label: Tensor
    box: Tensor | None = None

    def __len__(self) -> int:
        return int(self.score.shape[0])

    def select(self, index: Tensor | slice) -> "Proposals":
        """The rows ``index`` (a mask, indices or a slice) selects, every field (``box`` too)."""
        return Proposals(self.center[index], self.side[index], self.score[index], self.label[index],
                         None if self.box is None else self.box[index])  # fmt: skip

    def to(self, device: torch.device | str) -> "Proposals":
        """Every tensor on ``device``."""
        return Proposals(self.center.to(device), self.side.to(device), self.score.to(device), self.label.to(device),
                         None if self.box is None else self.box.to(device))  # fmt: skip

    @property
    def bev_boxes(self) -> Tensor:
        """Tensor[K, 4]: the squares as (x_min, y_min, x_max, y_max) (m)."""
        half = self.side[:, None] / 2
        return torch.cat([self.center - half, self.center + half], dim=1)


def local_maxima(scores: Tensor, kernel: int = 3) -> Tensor:
    """Bool Tensor[B, C, H, W]: entries equal to the maximum of their ``kernel`` x ``kernel`` neighbourhood."""
    return F.max_pool2d(scores, kernel, stride=1, padding=kernel // 2) == scores


def decode(
    heatmap: Tensor,
    regression: Tensor,
    grid: BEVGrid,
    top_k: int = 20,
    per_class: bool = False,
    min_score: float = 0.0,
    kernel: int = 3,
) -> list[Proposals]:
    """Top-K local maxima of the heatmaps, as squares.

    Args:
        heatmap (Tensor[B, C, NXo, NYo]): class logits (``RPNOutput.heatmap``).
        regression (Tensor[B, 3, NXo, NYo]): dx, dy, s (m).
        grid: the BEV grid; (NXo, NYo) must be ``grid.out_shape``.
        top_k: K, proposals per sample over all classes (the paper: 20 KITTI, 40 nuScenes), or per
            class when ``per_class``.
        min_score: only maxima with score >= min_score are kept.
        kernel: the local-maximum window (3).

    Returns:
        One ``Proposals`` per sample, at most K (K x C when ``per_class``) rows; fewer when there
        are fewer local maxima above ``min_score``.
    """
    B, C, H, W = heatmap.shape
    if (H, W) != tuple(grid.out_shape) or regression.shape != (B, 3, H, W):
        raise DataError(
            f"decode: heatmap {tuple(heatmap.shape)} and regression {tuple(regression.shape)} do not fit the grid's "
            f"output maps {grid.out_shape}"
        )
    if top_k < 1:
        raise ConfigError(f"decode option top_k must be >= 1, got {top_k}")
    scores = torch.sigmoid(heatmap.float())
    masked = torch.where(local_maxima(scores, kernel) & (scores >= min_score), scores, torch.full_like(scores, -1.0))
    if per_class:
        val, idx = masked.view(B, C, H * W).topk(min(top_k, H * W), dim=2)  # [B, C, k]
        label = torch.arange(C, device=heatmap.device)[None, :, None].expand_as(idx)
        val, idx, label = val.reshape(B, -1), idx.reshape(B, -1), label.reshape(B, -1)
        val, order = val.sort(dim=1, descending=True)
        idx, label = idx.gather(1, order), label.gather(1, order)
    else:
        val, flat = masked.view(B, C * H * W).topk(min(top_k, C * H * W), dim=1)  # [B, k]
        label, idx = flat // (H * W), flat % (H * W)
    reg = regression.float().reshape(B, 3, H * W).gather(2, idx[:, None].expand(B, 3, idx.shape[1]))  # [B, 3, k]
    xc, yc = grid.cell_center(idx // W, idx % W, out=True)
    center = torch.stack([xc - reg[:, 0], yc - reg[:, 1]], dim=2)  # [B, k, 2]
    side = reg[:, 2].clamp(min=0)
    keep = val >= 0
    return [Proposals(center[b][keep[b]], side[b][keep[b]], val[b][keep[b]], label[b][keep[b]]) for b in range(B)]

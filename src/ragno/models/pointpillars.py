"""The PointPillars baseline (PAPER.md "PointPillars baseline (PP_)"): ``arch=pointpillars``.

    pillars --encoder (PFN)--> [V, C] --scatter--> BEV [B, C, NX, NY]
        --block 1 (stride 2, C)----> --up x1--+
        --block 2 (stride 4, 2C)---> --up x2--+--concat [B, 6C, NX/2, NY/2]--> 1x1 class logits [B, A, ...]
        --block 3 (stride 8, 4C)---> --up x4--+                             --> 1x1 (dx, dy, ds)  [B, A, 3, ...]

The original 2D backbone (Lang et al. 2019; OpenPCDet ``BaseBEVBackbone`` with LAYER_NUMS [3, 5, 5],
LAYER_STRIDES [2, 2, 2], NUM_FILTERS [64, 128, 256], UPSAMPLE_STRIDES [1, 2, 4],
NUM_UPSAMPLE_FILTERS [128, 128, 128]): each block is a 3x3 convolution of its stride then
``layer_nums[i]`` 3x3 convolutions, each with BatchNorm (eps 1e-3, momentum 0.01) and ReLU; each
block's output is upsampled by a transposed convolution (kernel = stride) + BatchNorm + ReLU to
twice the width; the three maps are concatenated. C = ``width`` (the original 64 = ``net.width`` at
the paper's scale), so the channel counts scale with ``net.width`` like R-AGNO-RPN's.

The SSD-style head has one anchor per class and output cell (``ragno.models.anchors``), a 1x1
convolution to one sigmoid logit per anchor (its own class's score) and one to (dx, dy, ds) per
anchor: no rotation, no direction classifier. Output cells are the grid's output cells
(``voxel.out_stride`` must be the head's stride, 2). ``decode`` turns the raw output into
``Proposals``: the ``pre_nms`` best anchors per sample, decoded to squares, class-aware exact greedy
NMS at ``nms_iou`` (``ragno.models.nms``; the original: axis-aligned NMS at IoU 0.5 over the best
1000), then the ``top_k`` best.

``AnchorLoss`` is the training loss: sigmoid focal loss (alpha 0.25, gamma 2) over positive and
negative anchors + smooth L1 (beta 1/9) on (dx, dy, ds) of positives, both divided by the number of
positive anchors (at least 1), weighted 1 and 2 as in the original.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ragno.data.grid import BEVGrid
from ragno.errors import ConfigError, DataError
from ragno.models.anchors import AnchorSet, anchor_spec, assign, decode_squares, make_anchors, square_boxes
from ragno.models.decode import Proposals
from ragno.models.losses import LossOutput
from ragno.models.nms import nms
from ragno.models.scatter import scatter_to_bev
from ragno.structures import CLASSES, Batch

BN = {"eps": 1e-3, "momentum": 0.01}


@dataclass(frozen=True)
class AnchorOutput:
    """Raw predictions of an anchor head on the output grid.

    Attributes:
        cls (Tensor[B, A, NXo, NYo]): one logit per anchor (anchor type a has class ``anchors.labels[a]``).
        box (Tensor[B, A, 3, NXo, NYo]): (dx, dy, ds) per anchor (``anchors.encode``).
        anchors: the anchor set the predictions refer to.
    """

    cls: Tensor
    box: Tensor
    anchors: AnchorSet


def _conv(c_in: int, c_out: int, stride: int) -> list[nn.Module]:
    return [nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False), nn.BatchNorm2d(c_out, **BN), nn.ReLU(inplace=True)]


class PillarBackbone(nn.Module):
    """The original PointPillars 2D backbone: Tensor[B, C, NX, NY] -> Tensor[B, sum(up_filters), NX/s0*u0, NY/s0*u0].

    Args:
        in_channels: channels of the scattered pillar map.
        layer_nums: extra 3x3 convolutions per block (after its strided one).
        layer_strides: stride of each block's first convolution.
        num_filters: channels of each block.
        upsample_strides: upsampling factor of each block's output (all blocks must land on one size).
        upsample_filters: channels of each upsampled map.
    """

    def __init__(
        self,
        in_channels: int,
        layer_nums: Sequence[int] = (3, 5, 5),
        layer_strides: Sequence[int] = (2, 2, 2),
        num_filters: Sequence[int] = (64, 128, 256),
        upsample_strides: Sequence[int] = (1, 2, 4),
        upsample_filters: Sequence[int] = (128, 128, 128),
    ) -> None:
        super().__init__()
        n = len(layer_nums)
        if not (len(layer_strides) == len(num_filters) == len(upsample_strides) == len(upsample_filters) == n) or n == 0:
            raise ConfigError(
                "arch: layer_nums, layer_strides, num_filters, upsample_strides and upsample_filters need one entry per block"
            )
        total = 1
        strides = []
        for s in layer_strides:
            total *= int(s)
            strides.append(total)
        out_strides = {st / int(u) for st, u in zip(strides, upsample_strides)}
        if len(out_strides) != 1:
            raise ConfigError(f"arch: blocks of total strides {strides} upsampled by {list(upsample_strides)} do not land on one map size")
        self.out_stride = out_strides.pop()
        self.total_stride = total
        self.blocks = nn.ModuleList()
        self.deblocks = nn.ModuleList()
        c = in_channels
        for num, s, f, u, uf in zip(layer_nums, layer_strides, num_filters, upsample_strides, upsample_filters):
            mods = _conv(c, f, int(s))
            for _ in range(int(num)):
                mods += _conv(f, f, 1)
            self.blocks.append(nn.Sequential(*mods))
            self.deblocks.append(nn.Sequential(
                nn.ConvTranspose2d(f, uf, int(u), stride=int(u), bias=False), nn.BatchNorm2d(uf, **BN), nn.ReLU(inplace=True)
            ))
            c = f
        self.out_channels = int(sum(upsample_filters))

    def forward(self, x: Tensor) -> Tensor:
        ups = []
        for block, deblock in zip(self.blocks, self.deblocks):
            x = block(x)
            ups.append(deblock(x))
        return torch.cat(ups, dim=1)


def pillar_backbone(
    encoder: nn.Module | None, grid: BEVGrid, width: int, layer_nums: Sequence[int], layer_strides: Sequence[int],
    upsample_strides: Sequence[int],
) -> PillarBackbone:
    """The original 2D backbone of width C = ``width`` (blocks C, 2C, 4C, upsampled to 2C each) on
    ``encoder``'s features, checked against the grid's output stride.

    Raises:
        ConfigError: no LiDAR encoder with features, or a grid whose output stride is not the head's.
    """
    if encoder is None or not hasattr(encoder, "out_channels") or int(encoder.out_channels) < 1:
        raise ConfigError("arch=pointpillars needs a LiDAR voxel encoder with features (encoder=pfn)")
    w = int(width)
    widths, up = (w, 2 * w, 4 * w), (2 * w,) * len(layer_nums)
    backbone = PillarBackbone(encoder.out_channels, layer_nums, layer_strides, widths, upsample_strides, up)
    if grid.out_stride != backbone.out_stride:
        stride = int(backbone.out_stride)
        raise ConfigError(f"arch=pointpillars: voxel.out_stride must be the head's stride {stride}, got {grid.out_stride}")
    return backbone


def finish_head(net: nn.Module, pre_nms: int, nms_iou: float, bn_momentum: float) -> None:
    """Check the decoding options and set every batch norm's momentum (the encoder's too).

    Raises:
        ConfigError: pre_nms < 1, nms_iou outside [0, 1] or bn_momentum outside (0, 1].
    """
    if int(pre_nms) < 1 or not 0.0 <= float(nms_iou) <= 1.0:
        raise ConfigError(f"arch options pre_nms must be >= 1 and nms_iou in [0, 1], got {pre_nms}, {nms_iou}")
    if not 0.0 < float(bn_momentum) <= 1.0:
        raise ConfigError(f"arch option bn_momentum must be in (0, 1], got {bn_momentum}")
    for m in net.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            m.momentum = float(bn_momentum)


def bev_features(encoder: nn.Module, backbone: PillarBackbone, grid: BEVGrid, batch: Batch) -> Tensor:
    """Pillar features scattered to BEV and through the backbone: Tensor[B, C, NXo, NYo]. A grid that
    is not a multiple of the backbone's stride is padded with empty cells at its far edges (x max,
    y max) and the output cropped back to the grid's output cells."""
    feats = encoder(batch)  # [V, C]
    bev = scatter_to_bev(feats, batch.voxel_coords, batch.size, grid.nx, grid.ny)
    s = backbone.total_stride
    pad_x, pad_y = -grid.nx % s, -grid.ny % s
    if pad_x or pad_y:
        bev = F.pad(bev, (0, pad_y, 0, pad_x))
    H, W = grid.out_shape
    return backbone(bev)[:, :, :H, :W]


class PointPillars(nn.Module):
    """PointPillars with square anchors: ``Batch`` -> ``AnchorOutput``; ``decode`` -> ``Proposals``.

    Args:
        encoder: a voxel encoder (``encoders.py`` contract; ``PFNEncoder`` in the PP presets).
        grid: the BEV grid; its output cells (``voxel.out_stride``) are the head's cells.
        classes: class names, in label order (one anchor type each).
        width: C, the first block's channels (the original: 64); blocks C, 2C, 4C, upsampled to 2C each.
        layer_nums, layer_strides, upsample_strides: the backbone (the original: [3, 5, 5], [2, 2, 2], [1, 2, 4]).
        anchors: per class ``{size: [w, l], matched, unmatched}`` (None: the original's, ``anchors.PRIOR_BOXES``).
        pre_nms: anchors per sample that enter NMS (the original: 1000).
        nms_iou: NMS threshold (the original: 0.5).
        min_score: proposals below this score are dropped (0: none).
        bn_momentum: momentum of every batch norm of the network, the encoder's included (the
            original: 0.01, for its ~300k steps; short runs need more, e.g. PyTorch's 0.1, or the
            running statistics used in evaluation stay near their initial values).

    A grid whose cells are not a multiple of the backbone's total stride (8) is padded with empty
    cells at its far edges and the output cropped back to ``grid.out_shape``.

    Raises:
        ConfigError: a grid whose output stride is not the head's.
    """

    def __init__(
        self,
        encoder: nn.Module,
        grid: BEVGrid,
        classes: Sequence[str] = CLASSES,
        width: int = 64,
        layer_nums: Sequence[int] = (3, 5, 5),
        layer_strides: Sequence[int] = (2, 2, 2),
        upsample_strides: Sequence[int] = (1, 2, 4),
        anchors: Mapping[str, Mapping] | None = None,
        pre_nms: int = 1000,
        nms_iou: float = 0.5,
        min_score: float = 0.0,
        bn_momentum: float = 0.01,
    ) -> None:
        super().__init__()
        self.encoder = encoder
        self.backbone = pillar_backbone(encoder, grid, width, layer_nums, layer_strides, upsample_strides)
        spec = anchor_spec(list(classes), anchors)
        self.grid = grid
        self.classes = tuple(classes)
        a = make_anchors(grid, spec)
        self.register_buffer("anchor_x", a.x, persistent=False)
        self.register_buffer("anchor_y", a.y, persistent=False)
        self.register_buffer("anchor_sides", a.sides, persistent=False)
        self.register_buffer("anchor_labels", a.labels, persistent=False)
        self.register_buffer("anchor_matched", a.matched, persistent=False)
        self.register_buffer("anchor_unmatched", a.unmatched, persistent=False)
        self.num_anchors = a.num_types
        c = self.backbone.out_channels
        self.cls_head = nn.Conv2d(c, self.num_anchors, 1)
        self.box_head = nn.Conv2d(c, self.num_anchors * 3, 1)
        # The original's prior: every anchor starts at score 0.01 (focal loss init), boxes at the anchor.
        nn.init.constant_(self.cls_head.bias, -4.595)
        nn.init.normal_(self.box_head.weight, std=1e-3)
        nn.init.zeros_(self.box_head.bias)
        self.pre_nms, self.nms_iou, self.min_score = int(pre_nms), float(nms_iou), float(min_score)
        self.num_classes = len(self.classes)
        finish_head(self, pre_nms, nms_iou, bn_momentum)

    @property
    def anchors(self) -> AnchorSet:
        return AnchorSet(self.anchor_x, self.anchor_y, self.anchor_sides, self.anchor_labels, self.anchor_matched, self.anchor_unmatched)

    def forward(self, batch: Batch) -> AnchorOutput:
        """Raw predictions: class logits Tensor[B, A, NXo, NYo], box deltas Tensor[B, A, 3, NXo, NYo]."""
        x = bev_features(self.encoder, self.backbone, self.grid, batch)
        B, (H, W) = x.shape[0], self.grid.out_shape
        return AnchorOutput(cls=self.cls_head(x), box=self.box_head(x).reshape(B, self.num_anchors, 3, H, W), anchors=self.anchors)

    def decode(self, out: AnchorOutput, grid: BEVGrid | None = None, top_k: int = 20) -> list[Proposals]:
        """Proposals per sample: best ``pre_nms`` anchors -> squares -> class-aware NMS -> best ``top_k``.

        Args:
            out: this network's output; grid: unused (the anchors carry their cells), for
                ``RPNModule.propose``'s call.
            top_k: proposals per sample at most.
        """
        if top_k < 1:
            raise ConfigError(f"decode option top_k must be >= 1, got {top_k}")
        anchors = out.anchors
        B, A, H, W = out.cls.shape
        n = A * H * W
        scores = torch.sigmoid(out.cls.float()).reshape(B, n)
        deltas = out.box.float().permute(0, 1, 3, 4, 2).reshape(B, n, 3)
        k = min(self.pre_nms, n)
        val, idx = scores.topk(k, dim=1)  # [B, k], by decreasing score
        a_type, cell = idx // (H * W), idx % (H * W)
        a_center = torch.stack([anchors.x[cell // W], anchors.y[cell % W]], dim=2)  # [B, k, 2]
        center, side = decode_squares(deltas.gather(1, idx[..., None].expand(B, k, 3)), a_center, anchors.sides[a_type])
        label = anchors.labels[a_type]
        valid = val >= self.min_score
        keep = nms(square_boxes(center, side), val, self.nms_iou, valid=valid, labels=label)
        # Kept anchors stay in decreasing score order; take the first top_k of each sample.
        rank = torch.cumsum(keep.long(), dim=1)
        keep &= rank <= int(top_k)
        return [Proposals(center[b][keep[b]], side[b][keep[b]], val[b][keep[b]], label[b][keep[b]]) for b in range(B)]


def sigmoid_focal_loss(logits: Tensor, target: Tensor, alpha: float = 0.25, gamma: float = 2.0) -> Tensor:
    """Element-wise sigmoid focal loss (Lin et al. 2017), float32.

    ``-alpha t (1 - p)^gamma log p - (1 - alpha)(1 - t) p^gamma log(1 - p)``, with log-sigmoids of the
    logits (finite for any logit).
    """
    x, t = logits.float(), target.float()
    p = torch.sigmoid(x)
    pos = alpha * t * (1 - p).pow(gamma) * F.logsigmoid(x)
    neg = (1 - alpha) * (1 - t) * p.pow(gamma) * F.logsigmoid(-x)
    return -(pos + neg)


class AnchorLoss(nn.Module):
    """``(AnchorOutput, Batch) -> LossOutput``: anchor assignment from ``batch.boxes`` + focal + smooth L1.

    Args:
        cls_weight, reg_weight: weights of the classification and box losses (the original: 1, 2).
        alpha, gamma: focal loss parameters (the original: 0.25, 2).
        smooth_l1_beta: smooth L1's beta (the original's sigma 3 -> 1/9).

    Both terms are sums over the batch divided by the number of positive anchors (>= 1); ignored
    anchors (between the thresholds, or near ``IGNORE`` boxes) take no part. ``LossOutput.num_positive``
    is the number of positive anchors.
    """

    def __init__(
        self, cls_weight: float = 1.0, reg_weight: float = 2.0, alpha: float = 0.25, gamma: float = 2.0, smooth_l1_beta: float = 1.0 / 9.0
    ) -> None:
        super().__init__()
        if min(cls_weight, reg_weight, smooth_l1_beta, gamma) < 0 or not 0.0 <= alpha <= 1.0:
            raise ConfigError(
                f"loss options cls_weight, reg_weight, gamma, smooth_l1_beta must be >= 0 and alpha in [0, 1], "
                f"got {cls_weight}, {reg_weight}, {gamma}, {smooth_l1_beta}, {alpha}"
            )
        self.cls_weight, self.reg_weight = float(cls_weight), float(reg_weight)
        self.alpha, self.gamma, self.smooth_l1_beta = float(alpha), float(gamma), float(smooth_l1_beta)

    def forward(self, pred: AnchorOutput, batch: Batch) -> LossOutput:
        if not isinstance(pred, AnchorOutput):
            raise ConfigError(f"loss=AnchorLoss needs an anchor network's output (arch=pointpillars), got {type(pred).__name__}")
        B, A, H, W = pred.cls.shape
        if len(batch.boxes) != B:
            raise DataError(f"loss: {len(batch.boxes)} box lists for a batch of {B}")
        t = assign(pred.anchors, batch.boxes)
        logits = pred.cls.float().reshape(B, A, H * W)
        weight = (t.positive | t.negative).float()
        n_pos = t.positive.sum().float()
        norm = n_pos.clamp(min=1)
        cls = (sigmoid_focal_loss(logits, t.positive.float(), self.alpha, self.gamma) * weight).sum() / norm
        deltas = pred.box.float().permute(0, 1, 3, 4, 2).reshape(B, A, H * W, 3)
        sl1 = F.smooth_l1_loss(deltas, t.regression, reduction="none", beta=self.smooth_l1_beta).sum(dim=3)
        reg = (sl1 * t.positive.float()).sum() / norm
        return LossOutput(total=self.cls_weight * cls + self.reg_weight * reg, cls=cls, reg=reg, num_positive=n_pos)

"""The RPN loss (PAPER.md "Targets and loss"): focal loss on the heatmaps + smooth L1 at positive cells.

    L = cls_weight * L_cls + reg_weight * L_reg
    L_cls = -1/N sum_{c,u,v} (1 - p)^alpha log(p)                  where the target is 1
                             (1 - t)^beta p^alpha log(1 - p)        elsewhere
    L_reg = 1/N_pos sum_{positive cells} SL1(dx) + SL1(dy) + SL1(s)

Decisions:
* N counts the target entries equal to 1 over classes, cells and the batch (CenterNet); N_pos counts
  the positive cells (``Batch.positive``). They differ only when objects of two classes share a cell.
  Both are clamped to >= 1, so a batch without objects gives the negatives' loss and L_reg = 0.
* log(p) and log(1 - p) are log-sigmoids of the logits (exact and finite for any logit, no clamp);
  the loss is computed in float32 whatever the predictions' dtype.
* Smooth L1's beta defaults to 1/9 (SECOND's sigma = 3, the implementation the paper's loss values
  come from): dx, dy are within +-0.125 m, where beta = 1 would leave them in the quadratic part.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ragno.errors import ConfigError, DataError
from ragno.models.rpn import RPNOutput
from ragno.structures import Batch


@dataclass(frozen=True)
class LossOutput:
    """Scalar losses (0-dim tensors): ``total`` (to backpropagate), ``cls``, ``reg`` (unweighted),
    ``num_positive`` (N of the focal loss, before clamping)."""

    total: Tensor
    cls: Tensor
    reg: Tensor
    num_positive: Tensor


def focal_loss(
    logits: Tensor, target: Tensor, alpha: float = 2.0, beta: float = 4.0, ignore: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """CenterNet's penalty-reduced focal loss, summed (not normalised).

    Args:
        logits (Tensor[B, C, H, W]): heatmap logits.
        target (Tensor[B, C, H, W]): Gaussian heatmaps in [0, 1], exactly 1 at object cells.
        ignore (Tensor[B, H, W] bool | None): cells of ``IGNORE`` boxes: no negative term there (an
            object's own positive entry still counts).

    Returns:
        (sum of the loss over every entry, number of entries equal to 1), float32 0-dim tensors.
    """
    x, t = logits.float(), target.float()
    pos = t.eq(1.0)
    p = torch.sigmoid(x)
    pos_term = (1 - p).pow(alpha) * F.logsigmoid(x)
    neg_term = (1 - t).pow(beta) * p.pow(alpha) * F.logsigmoid(-x)
    if ignore is not None:
        neg_term = neg_term * (~ignore).unsqueeze(1).to(neg_term.dtype)
    loss = -torch.where(pos, pos_term, neg_term).sum()
    return loss, pos.sum().to(torch.float32)


def regression_loss(pred: Tensor, target: Tensor, positive: Tensor, beta: float = 1.0 / 9.0) -> tuple[Tensor, Tensor]:
    """Smooth L1 of (dx, dy, s) at positive cells, summed over channels and cells (not normalised).

    Args:
        pred, target (Tensor[B, 3, H, W]): predicted and target (dx, dy, s) (m).
        positive (Tensor[B, H, W], bool): cells holding an object centre.

    Returns:
        (the sum, number of positive cells), float32 0-dim tensors.
    """
    sl1 = F.smooth_l1_loss(pred.float(), target.float(), reduction="none", beta=beta).sum(dim=1)  # [B, H, W]
    mask = positive.to(sl1.dtype)
    return (sl1 * mask).sum(), mask.sum()


#: Smallest side (m) whose log the ``size="log"`` loss takes (cells without an object have s = 0).
MIN_SIDE = 1e-3


class RPNLoss(nn.Module):
    """``(RPNOutput, Batch with targets) -> LossOutput``.

    Args:
        cls_weight, reg_weight: gamma_cls, gamma_reg (the paper: 1, 1).
        alpha, beta: focal loss exponents (the paper: 2, 4).
        smooth_l1_beta: where smooth L1 turns from quadratic to linear (m).
        size: "linear": smooth L1 on s in metres (the paper); "log": on log s (``net.size=log``,
            the regression head's log code; ``ragno.compose.build`` sets it from ``net.size``): a 25 % error costs
            a pedestrian what it costs a car.
    """

    def __init__(
        self,
        cls_weight: float = 1.0,
        reg_weight: float = 1.0,
        alpha: float = 2.0,
        beta: float = 4.0,
        smooth_l1_beta: float = 1.0 / 9.0,
        size: str = "linear",
    ) -> None:
        super().__init__()
        if cls_weight < 0 or reg_weight < 0 or smooth_l1_beta < 0:
            raise ConfigError(
                f"loss options cls_weight, reg_weight, smooth_l1_beta must be >= 0, got {cls_weight}, {reg_weight}, {smooth_l1_beta}"
            )
        if size not in ("linear", "log"):
            raise ConfigError(f"loss option size must be 'linear' or 'log' (net.size), got {size!r}")
        self.size = size
        self.cls_weight, self.reg_weight = float(cls_weight), float(reg_weight)
        self.alpha, self.beta, self.smooth_l1_beta = float(alpha), float(beta), float(smooth_l1_beta)

    def forward(self, pred: RPNOutput, batch: Batch) -> LossOutput:
        if batch.heatmap is None or batch.regression is None or batch.positive is None:
            raise DataError("loss: the batch has no targets (unlabelled data); build targets to train")
        if pred.heatmap.shape != batch.heatmap.shape or pred.regression.shape != batch.regression.shape:
            raise DataError(
                f"loss: predictions {tuple(pred.heatmap.shape)} / {tuple(pred.regression.shape)} and targets "
                f"{tuple(batch.heatmap.shape)} / {tuple(batch.regression.shape)} differ: the model's grid and the targets' grid differ"
            )
        cls_sum, n = focal_loss(pred.heatmap, batch.heatmap, self.alpha, self.beta, batch.ignore)
        pred_reg, target_reg = pred.regression, batch.regression
        if self.size == "log":  # the side's error on a log scale: relative, the same for every class
            pred_reg = torch.cat([pred_reg[:, :2], pred_reg[:, 2:].float().clamp(min=MIN_SIDE).log()], dim=1)
            target_reg = torch.cat([target_reg[:, :2], target_reg[:, 2:].float().clamp(min=MIN_SIDE).log()], dim=1)
        reg_sum, n_pos = regression_loss(pred_reg, target_reg, batch.positive, self.smooth_l1_beta)
        cls = cls_sum / n.clamp(min=1)
        reg = reg_sum / n_pos.clamp(min=1)
        return LossOutput(total=self.cls_weight * cls + self.reg_weight * reg, cls=cls, reg=reg, num_positive=n)

"""Focal + smooth L1 loss against hand-computed values."""

from __future__ import annotations

import math

import pytest
import torch

from ragno.errors import ConfigError, DataError
from ragno.models.losses import RPNLoss, focal_loss, regression_loss
from ragno.models.rpn import RPNOutput
from ragno.structures import Batch


def _sig(x: float) -> float:
    return 1 / (1 + math.exp(-x))


def _batch(heatmap: torch.Tensor | None, regression: torch.Tensor | None, positive: torch.Tensor | None) -> Batch:
    return Batch(
        images=torch.zeros(1, 3, 4, 4), image_sizes=torch.tensor([[4, 4]]), lidar_to_image=torch.zeros(1, 3, 4),
        voxel_features=torch.zeros(0, 15), voxel_num_points=torch.zeros(0), voxel_coords=torch.zeros(0, 3, dtype=torch.long),
        main_pixels=torch.zeros(0, 2), boxes=[], dontcare=[], infos=[], heatmap=heatmap, regression=regression, positive=positive,
    )  # fmt: skip


LOGITS = torch.tensor([[[[0.0, 1.0], [-1.0, 2.0]]]])  # [1, 1, 2, 2]
TARGET = torch.tensor([[[[1.0, 0.5], [0.0, 0.0]]]])


def _focal_by_hand() -> float:
    pos = (1 - _sig(0.0)) ** 2 * math.log(_sig(0.0))  # the cell whose target is 1
    negs = [(1 - t) ** 4 * _sig(x) ** 2 * math.log(1 - _sig(x)) for x, t in ((1.0, 0.5), (-1.0, 0.0), (2.0, 0.0))]
    return -(pos + sum(negs))


def test_focal_on_2x2_map() -> None:
    loss, n = focal_loss(LOGITS, TARGET)
    assert n.item() == 1.0
    assert loss.item() == pytest.approx(_focal_by_hand(), rel=1e-6)
    assert loss.item() == pytest.approx(1.889890, abs=1e-5)


def test_focal_ignores_negatives_in_ignore_cells_only() -> None:
    """An ignored cell drops its negative term; the positive cell counts even when marked."""
    ignore = torch.tensor([[[False, True], [False, False]]])  # the cell of logit 1, target 0.5
    loss, n = focal_loss(LOGITS, TARGET, ignore=ignore)
    dropped = -((1 - 0.5) ** 4 * _sig(1.0) ** 2 * math.log(1 - _sig(1.0)))
    assert n.item() == 1.0 and loss.item() == pytest.approx(_focal_by_hand() - dropped, rel=1e-6)
    every = torch.ones(1, 2, 2, dtype=torch.bool)
    loss_all, _ = focal_loss(LOGITS, TARGET, ignore=every)
    assert loss_all.item() == pytest.approx(-(1 - _sig(0.0)) ** 2 * math.log(_sig(0.0)), rel=1e-6)  # the positive alone
    # the RPN loss passes the batch's mask on
    pred = RPNOutput(heatmap=LOGITS, regression=torch.zeros(1, 3, 2, 2))
    b = _batch(TARGET, torch.zeros(1, 3, 2, 2), torch.zeros(1, 2, 2, dtype=torch.bool))
    b.ignore = ignore
    assert RPNLoss()(pred, b).cls.item() == pytest.approx(loss.item(), rel=1e-6)


def test_smooth_l1_at_positive_cells() -> None:
    pred = torch.zeros(1, 3, 2, 2)
    target = torch.zeros(1, 3, 2, 2)
    pred[0, :, 0, 0] = torch.tensor([0.1, -0.2, 3.0])
    target[0, :, 0, 0] = torch.tensor([0.0, 0.0, 2.0])
    pred[0, :, 1, 1] = torch.tensor([5.0, 5.0, 5.0])  # not positive: ignored
    pred[0, :, 0, 1] = torch.tensor([0.05, 0.0, 1.0])
    target[0, :, 0, 1] = torch.tensor([0.0, 0.0, 1.0])
    positive = torch.tensor([[[True, True], [False, False]]])
    b = 1 / 9
    sl1 = lambda d: 0.5 * d * d / b if abs(d) < b else abs(d) - 0.5 * b  # noqa: E731
    by_hand = sl1(0.1) + sl1(0.2) + sl1(1.0) + sl1(0.05)
    total, n = regression_loss(pred, target, positive)
    assert n.item() == 2.0
    assert total.item() == pytest.approx(by_hand, rel=1e-5)
    assert total.item() == pytest.approx(0.045 + (0.2 - 1 / 18) + (1 - 1 / 18) + 0.01125, rel=1e-5)

    out = RPNLoss(cls_weight=2.0, reg_weight=0.5)(RPNOutput(LOGITS.expand(1, 1, 2, 2), pred), _batch(TARGET, target, positive))
    assert out.cls.item() == pytest.approx(_focal_by_hand(), rel=1e-6)
    assert out.reg.item() == pytest.approx(by_hand / 2, rel=1e-5)
    assert out.total.item() == pytest.approx(2.0 * out.cls.item() + 0.5 * out.reg.item(), rel=1e-6)
    assert out.num_positive.item() == 1.0


def test_normalised_by_positives_over_batch_and_classes() -> None:
    logits = torch.randn(2, 3, 4, 4)
    target = torch.rand(2, 3, 4, 4) * 0.9
    target[0, 1, 2, 2] = target[1, 0, 0, 3] = target[1, 2, 1, 1] = 1.0
    loss_sum, n = focal_loss(logits, target)
    assert n.item() == 3.0
    zeros = torch.zeros(2, 3, 4, 4)
    out = RPNLoss()(RPNOutput(logits, zeros), _batch(target, zeros, torch.zeros(2, 4, 4, dtype=torch.bool)))
    assert out.cls.item() == pytest.approx(loss_sum.item() / 3, rel=1e-6)


def test_zero_positives_are_safe() -> None:
    logits = torch.randn(2, 3, 4, 4, requires_grad=True)
    reg = torch.randn(2, 3, 4, 4, requires_grad=True)
    target = torch.rand(2, 3, 4, 4) * 0.5
    out = RPNLoss()(RPNOutput(logits, reg), _batch(target, torch.zeros(2, 3, 4, 4), torch.zeros(2, 4, 4, dtype=torch.bool)))
    neg_by_hand = -((1 - target) ** 4 * torch.sigmoid(logits) ** 2 * torch.log(1 - torch.sigmoid(logits))).sum()
    assert out.num_positive.item() == 0
    assert out.cls.item() == pytest.approx(neg_by_hand.item(), rel=1e-5)
    assert out.reg.item() == 0.0
    out.total.backward()
    assert torch.isfinite(logits.grad).all() and torch.all(reg.grad == 0)


def test_extreme_logits_stay_finite() -> None:
    logits = torch.tensor([[[[100.0, -100.0], [100.0, -100.0]]]], requires_grad=True)
    target = torch.tensor([[[[1.0, 1.0], [0.0, 0.0]]]])
    loss, _ = focal_loss(logits, target)
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(logits.grad).all()
    assert loss.item() == pytest.approx(100.0 + 100.0, rel=1e-4)  # the wrong ones: -log(sigmoid(-100)) ~ 100


def test_missing_targets_and_shape_mismatch() -> None:
    pred = RPNOutput(torch.zeros(1, 1, 2, 2), torch.zeros(1, 3, 2, 2))
    with pytest.raises(DataError, match="no targets"):
        RPNLoss()(pred, _batch(None, None, None))
    with pytest.raises(DataError, match="grid"):
        RPNLoss()(pred, _batch(torch.zeros(1, 1, 4, 4), torch.zeros(1, 3, 4, 4), torch.zeros(1, 4, 4, dtype=torch.bool)))
    with pytest.raises(ConfigError, match=">= 0"):
        RPNLoss(cls_weight=-1)


def test_log_size_loss_is_relative() -> None:
    """size="log": the side's smooth L1 is on log s, so a 25 % error costs a 1 m pedestrian what it
    costs a 4 m car, while dx, dy are compared in metres as before."""
    def loss_for(side: float, pred_side: float, size: str) -> float:
        reg_t = torch.zeros(1, 3, 2, 2)
        reg_t[0, 2, 0, 0] = side
        reg_p = reg_t.clone()
        reg_p[0, 2, 0, 0] = pred_side
        pos = torch.zeros(1, 2, 2, dtype=torch.bool)
        pos[0, 0, 0] = True
        hm = torch.zeros(1, 1, 2, 2)
        hm[0, 0, 0, 0] = 1.0
        out = RPNLoss(size=size)(RPNOutput(heatmap=torch.zeros(1, 1, 2, 2), regression=reg_p), _batch(hm, reg_t, pos))
        return float(out.reg)

    assert loss_for(1.0, 1.25, "log") == pytest.approx(loss_for(4.0, 5.0, "log"), abs=1e-6)
    assert loss_for(1.0, 1.25, "log") == pytest.approx(math.log(1.25) - 0.5 / 9, abs=1e-6)
    assert loss_for(4.0, 5.0, "linear") == pytest.approx(1.0 - 0.5 / 9, abs=1e-6)
    with pytest.raises(ConfigError, match="size"):
        RPNLoss(size="sqrt")

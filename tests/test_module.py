"""The LightningModule on hand-made samples: it trains (loss falls) and validates."""

from __future__ import annotations

import lightning as L
import pytest
import torch

from ragno.data.grid import BEVGrid
from ragno.models.rpn import build_rpn
from ragno.compose.module import RPNModule, one_cycle_pct

from factories import fake_datamodule

GRID = BEVGrid(cell=0.5, out_stride=4)  # 100 x 100 input cells, 25 x 25 output


def _datamodule(n: int = 4):
    return fake_datamodule(GRID, n=n)


def test_module_overfits_a_few_samples():
    L.seed_everything(0)
    model = build_rpn("none", "ndt", "none", merge="softmax", width=16, grid=GRID)
    module = RPNModule(model, GRID, lr=3e-3, one_cycle=False)
    dm = _datamodule()
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    with torch.no_grad():
        before = float(module.loss(module.model(batch), batch).total)
    trainer = L.Trainer(max_steps=80, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, limit_val_batches=0, accelerator="cpu")
    trainer.fit(module, datamodule=dm)
    module.eval()
    with torch.no_grad():
        after = float(module.loss(module.model(batch), batch).total)
    # In eval mode, i.e. with the running statistics: with the voxel BatchNorms' former momentum 0.01 they
    # still lagged after 80 steps and the eval-mode loss stayed at 0.95 x the start (training mode: 0.004 x).
    assert after < 0.1 * before, (before, after)  # 80 steps: 0.004 of the start seen


def test_module_validation_logs_loss_and_uses_one_cycle():
    model = build_rpn("resnet18_fpn", "ndt", "concat", merge="max", width=16, grid=GRID)
    module = RPNModule(model, GRID)
    trainer = L.Trainer(fast_dev_run=True, logger=False, enable_progress_bar=False, enable_model_summary=False, accelerator="cpu")
    trainer.fit(module, datamodule=_datamodule())
    assert "val/loss" in trainer.callback_metrics
    sched = trainer.lr_scheduler_configs[0].scheduler
    assert isinstance(sched, torch.optim.lr_scheduler.OneCycleLR)


def test_one_cycle_of_10_steps_with_a_10_percent_warm_up_runs():
    """0.1 of 10 steps ends PyTorch's warm-up on step 0, a division by zero at the first step (a 2-epoch run
    of 19 frames at batch 4 met it); the warm-up then takes 2 steps, and every other case is unchanged."""
    assert one_cycle_pct(0.1, 10) == 0.2 and one_cycle_pct(0.1, 400) == 0.1 and one_cycle_pct(0.3, 10) == 0.3
    opt = torch.optim.Adam([torch.zeros(1, requires_grad=True)], lr=1e-3)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=1e-3, total_steps=10, pct_start=one_cycle_pct(0.1, 10))
    lrs = []  # the lr of each of the 10 optimiser steps
    for _ in range(10):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert lrs.index(max(lrs)) == 1 and max(lrs) == pytest.approx(1e-3) and lrs[-1] < 1e-6

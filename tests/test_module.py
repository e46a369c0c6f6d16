"""The LightningModule on hand-made samples: it trains (loss falls) and validates."""

from __future__ import annotations

import lightning as L
import torch

from ragno.data.grid import BEVGrid
from ragno.models.rpn import build_rpn
from ragno.module import RPNModule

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

"""The LightningModule: a region proposal network trained with its loss, validated with BEV AP.

The network always returns raw predictions (``RPNOutput``); this module calls the loss in training
and ``decode`` + the metric in validation.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Sequence

import lightning as L
import torch
from torch import nn

from ragno.data.grid import BEVGrid
from ragno.models.decode import Proposals, decode
from ragno.models.losses import RPNLoss
from ragno.structures import CLASSES, IGNORE, Batch, Boxes


def boxes_on_grid(boxes: Sequence[Boxes], grid: BEVGrid) -> list[Boxes]:
    """``boxes`` (per sample) with the class boxes centred off ``grid`` relabelled ``IGNORE``.

    The network cannot propose an object whose centre has no output cell (KITTI labels reach
    beyond 50 m): as ground truth it would cap every model's recall, so, as for the targets
    (``Targets.num_outside``), validation ignores it (a proposal on it is no error either).
    """
    out = []
    for b in boxes:
        off = (b.label != IGNORE) & ~grid.inside(b.center[:, :2])
        out.append(dataclasses.replace(b, label=torch.where(off, torch.full_like(b.label, IGNORE), b.label)) if bool(off.any()) else b)
    return out


def model_components(model: nn.Module) -> dict[str, list[nn.Parameter]]:
    """The parameters of each component of ``model``: ``model.grad_components()`` when it has it
    (R-AGNO-RPN: image_branch, encoder, fusion, bev_core, cls_head, reg_head), else its direct children."""
    if callable(getattr(model, "grad_components", None)):
        return dict(model.grad_components())
    return {name: list(child.parameters()) for name, child in model.named_children()}


def component_grad_norms(model: nn.Module) -> dict[str, torch.Tensor]:
    """L2 norm of the gradients of each component of ``model`` that has any, and ``total`` over all
    (0-dim tensors, float32). Components: ``model.grad_components()`` (name -> parameters) when the
    model has it (R-AGNO-RPN: image_branch, encoder, fusion, bev_core, cls_head, reg_head), else its
    direct children; components without gradients (frozen, unused) are left out."""
    parts = model_components(model)
    out: dict[str, torch.Tensor] = {}
    squares = []
    for name, params in parts.items():
        grads = [p.grad.detach().float() for p in params if p.grad is not None]
        if not grads:
            continue
        sq = torch.stack([g.pow(2).sum() for g in grads]).sum()
        out[name] = sq.sqrt()
        squares.append(sq)
    if squares:
        out["total"] = torch.stack(squares).sum().sqrt()
    return out


def one_cycle_pct(pct_start: float, total_steps: int) -> float:
    """``pct_start`` for ``OneCycleLR`` over ``total_steps``: the same, except where its warm-up would end on
    step 0 exactly (``pct_start * total_steps == 1``, e.g. 0.1 of 10 steps), which divides by zero inside
    PyTorch's scheduler at the first step; then the warm-up takes 2 steps (``2 / total_steps``)."""
    if total_steps > 2 and abs(pct_start * total_steps - 1.0) < 1e-9:
        return 2.0 / total_steps
    return pct_start


class RPNModule(L.LightningModule):
    """Training and validation of a region proposal network.

    Args:
        model: ``Batch -> RPNOutput`` (``RAGNORPN`` or a plugin's network).
        grid: the BEV grid the targets and proposals live on.
        loss: the training loss (default ``RPNLoss()``).
        metric: a factory of the validation metric (a torchmetrics ``Metric`` with
            ``update(proposals, boxes, dontcare, lidar_to_image)`` and ``compute() -> dict`` with
            "AP/<class>" and "mAP"), synced across ranks by torchmetrics; ``None`` validates the loss only.
        classes: class names, in heatmap channel order.
        top_k: proposals per sample (the paper: 20 KITTI, 40 nuScenes).
        lr: the one-cycle schedule's maximum learning rate (the paper: 1e-3).
        weight_decay: Adam's weight decay.
        one_cycle: use the one-cycle schedule (else a constant learning rate).
        pct_start: fraction of the steps spent warming up.
        frozen: components of ``model`` (``model_components``) that do not train: their parameters get
            no gradient and their batch norms keep the running statistics they have (eval mode), as when
            fine-tuning the heads of a pretrained network.

    Raises:
        ValueError: a ``frozen`` name that is not a component of ``model`` (naming the components).
    """

    def __init__(
        self,
        model: nn.Module,
        grid: BEVGrid,
        loss: nn.Module | None = None,
        metric: Callable[[], Any] | None = None,
        classes: Sequence[str] = CLASSES,
        top_k: int = 20,
        lr: float = 1e-3,
        weight_decay: float = 0.0,
        one_cycle: bool = True,
        pct_start: float = 0.3,
        frozen: Sequence[str] = (),
    ) -> None:
        super().__init__()
        self.model = model
        self.grid = grid
        self.loss = loss if loss is not None else RPNLoss()
        self.val_metric = metric() if metric is not None else None
        self.classes = tuple(classes)
        self.top_k = int(top_k)
        self.lr = float(lr)
        self.weight_decay = float(weight_decay)
        self.one_cycle = bool(one_cycle)
        self.pct_start = float(pct_start)
        self.frozen = tuple(frozen)
        self._frozen_norms = self._freeze(self.frozen)
        #: The resolved run config (a plain dict), saved in every checkpoint so that ``ragno eval``
        #: and ``ragno predict`` rebuild the network from the checkpoint alone (``ragno.compose.inference``).
        self.run_config: dict | None = None

    def _freeze(self, names: Sequence[str]) -> list[nn.Module]:
        """Stop the gradients of the named components; returns their batch norms (kept in eval mode)."""
        parts = model_components(self.model)
        unknown = [n for n in names if n not in parts]
        if unknown:
            raise ValueError(f"{unknown[0]!r} is not a component of this network (its components: {', '.join(parts)})")
        for name in names:
            for p in parts[name]:
                p.requires_grad_(False)
        modules = dict(self.model.named_modules())
        norms = []
        for name, m in modules.items():
            if not isinstance(m, nn.modules.batchnorm._BatchNorm):
                continue
            # a norm without affine parameters belongs to the nearest enclosing module that has parameters
            owner = m
            while not list(owner.parameters()) and name:
                name = name.rpartition(".")[0]
                owner = modules[name]
            params = list(owner.parameters())
            if params and not any(p.requires_grad for p in params):
                norms.append(m.eval())  # now: Lightning keeps each module's mode as it finds it
        return norms

    def train(self, mode: bool = True) -> "RPNModule":
        super().train(mode)
        for m in self._frozen_norms:  # a frozen component keeps its batch statistics
            m.eval()
        return self

    def forward(self, batch: Batch):
        return self.model(batch)

    def transfer_batch_to_device(self, batch: Batch, device: torch.device, dataloader_idx: int) -> Batch:
        return batch.to(device, non_blocking=True)

    def training_step(self, batch: Batch, batch_idx: int) -> torch.Tensor:
        out = self.model(batch)
        loss = self.loss(out, batch)
        terms = {"train/loss": loss.total, "train/cls": loss.cls, "train/reg": loss.reg}
        second = getattr(loss, "refine", None)  # a second stage's terms (ragno.models.two_stage)
        if second is not None:
            terms.update({f"train/refine_{k}": getattr(second, k) for k in ("total", "box", "heading", "direction", "iou")})
        self.log_dict(terms, batch_size=batch.size, prog_bar=False)
        self.log("loss", loss.total, batch_size=batch.size, prog_bar=True, logger=False)
        # this step's terms as numbers, for the divergence guard (ragno.runtime.guard)
        self.last_loss_terms = {"loss" if k == "train/loss" else k.removeprefix("train/"): float(v.detach()) for k, v in terms.items()}
        return loss.total

    def on_before_optimizer_step(self, optimizer: torch.optim.Optimizer) -> None:
        """Log the gradient norm of each component (``grad/<child>``, e.g. grad/backbone, grad/fusion,
        grad/cls_head) and of all parameters (``grad/total``), before clipping: which part learns."""
        norms = component_grad_norms(self.model)
        if norms:
            self.log_dict({f"grad/{k}": v for k, v in norms.items()}, on_step=True, on_epoch=False, batch_size=1)

    def validation_step(self, batch: Batch, batch_idx: int) -> None:
        out = self.model(batch)
        if batch.heatmap is not None:
            loss = self.loss(out, batch)
            self.log("val/loss", loss.total, batch_size=batch.size, sync_dist=True)
        if self.val_metric is not None:
            props = self.propose(out)
            self.val_metric.update(props, boxes_on_grid(batch.boxes, self.grid), batch.dontcare, batch.lidar_to_image)


    def propose(self, out: Any, top_k: int | None = None, stage: str = "final") -> list[Proposals]:
        """Proposals per sample from the network's raw output (``top_k``: None = the module's).

        A network with its own ``decode(out, grid, top_k=...)`` (an anchor-based one, or a second
        stage) decodes itself; otherwise ``out`` is an ``RPNOutput`` (class heatmaps + (dx, dy, s) maps).
        ``stage="rpn"``: a two-stage network's first-stage proposals (its RPN's squares, no boxes).
        """
        k = self.top_k if top_k is None else int(top_k)
        if stage not in ("final", "rpn"):
            raise ValueError(f"stage must be 'final' or 'rpn', got {stage!r}")
        if stage == "rpn":
            rpn = getattr(out, "rpn", None)
            if rpn is None:
                raise ValueError(f"stage='rpn' needs a network with a second stage (refine=...); this one is {type(self.model).__name__}")
            return decode(rpn.heatmap.float(), rpn.regression.float(), self.grid, top_k=k)
        own = getattr(self.model, "decode", None)
        if callable(own):
            return own(out, self.grid, top_k=k)
        return decode(out.heatmap.float(), out.regression.float(), self.grid, top_k=k)

    def on_validation_epoch_end(self) -> None:
        if self.val_metric is None:
            return
        result = self.val_metric.compute()
        self.val_metric.reset()
        # {"AP/Car": ..., "mAP": ...} -> "val/AP/Car", "val/mAP".
        logged = {f"val/{k}": torch.as_tensor(v, dtype=torch.float32) for k, v in result.items()}
        # NaN (a class without ground truth) would poison checkpoint selection: log 0 for mAP then.
        logged["val/mAP"] = torch.nan_to_num(logged["val/mAP"], nan=0.0)
        self.log_dict(logged, prog_bar=False, sync_dist=False)  # already synced by the metric
        self.log("mAP", logged["val/mAP"], prog_bar=True, logger=False)

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        if self.run_config is not None:
            import ragno

            checkpoint["ragno"] = {"config": self.run_config, "version": ragno.__version__}

    def configure_optimizers(self):
        """Adam and its learning-rate schedule.

        ``schedule`` (set by ``ragno.compose.build.build_module`` from ``optim.schedule``; None, the default,
        follows ``one_cycle``): "one_cycle" (max lr ``lr``, stepped every batch), "constant", or "step"
        (PointPillars': ``lr`` times ``gamma`` every ``step_epochs`` epochs, stepped every epoch).
        """
        trainable = [p for p in self.parameters() if p.requires_grad]  # frozen components are left out
        opt = torch.optim.Adam(trainable, lr=self.lr, weight_decay=self.weight_decay)
        schedule = getattr(self, "schedule", None) or ("one_cycle" if self.one_cycle else "constant")
        if schedule == "constant":
            return opt
        if schedule == "step":
            every, gamma = int(getattr(self, "step_epochs", 15)), float(getattr(self, "gamma", 0.8))
            step = torch.optim.lr_scheduler.StepLR(opt, step_size=every, gamma=gamma)
            return {"optimizer": opt, "lr_scheduler": {"scheduler": step, "interval": "epoch"}}
        if schedule != "one_cycle":
            raise ValueError(f"unknown learning-rate schedule {schedule!r} (one_cycle, step, constant)")
        total = max(int(self.trainer.estimated_stepping_batches), 1)
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=self.lr, total_steps=total, pct_start=one_cycle_pct(self.pct_start, total))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}

"""Build the network and the LightningModule from a composed ``train`` config."""

from __future__ import annotations

from typing import Any

from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf
from torch import nn

from ragno.data.build import grid_from_config
from ragno.data.errors import DataError
from ragno.models.rpn import RAGNORPN, check_combination
from ragno.module import RPNModule


def _component(node: DictConfig | None, **kwargs: Any) -> nn.Module | None:
    """Instantiate a component config (its ``name`` key is for people); no ``_target_`` -> None."""
    if node is None or node.get("_target_") is None:
        return None
    cfg = OmegaConf.to_container(node, resolve=True)
    cfg.pop("name", None)
    # Runtime arguments (the grid, channel counts) are passed to the partial, so that Hydra does not
    # turn objects such as BEVGrid into configs.
    return instantiate(cfg, _partial_=True)(**kwargs)


def _merge_op(cfg: DictConfig) -> Any:
    op = cfg.merge.op
    return instantiate(op) if isinstance(op, DictConfig) else str(op)


def build_network(cfg: DictConfig) -> RAGNORPN:
    """backbone + encoder + fusion + merge of the config, with matching channels.

    Raises:
        DataError: a combination that cannot work, naming the options.
    """
    names = {g: cfg[g].get("name", "?") for g in ("backbone", "encoder", "fusion")}
    modality = cfg.net.get("modality") if names["fusion"] == "none" else None
    check_combination(names["backbone"], names["encoder"], names["fusion"], modality)
    grid = grid_from_config(cfg)
    merge = _merge_op(cfg)
    backbone = _component(cfg.backbone, merge=merge)
    encoder = _component(cfg.encoder, grid=grid)
    if getattr(encoder, "needs_grouped_points", False) and cfg.voxel.get("max_group") is None:
        raise DataError(f"encoder={names['encoder']} needs each voxel's raw points: set voxel.max_group (e.g. voxel.max_group=32)")
    fusion = _component(
        cfg.fusion,
        image_channels=getattr(backbone, "out_channels", 0),
        lidar_channels=getattr(encoder, "out_channels", 0),
        grid=grid,
    )
    if fusion is None:
        raise DataError(f"fusion={names['fusion']} has no _target_")
    return RAGNORPN(backbone, encoder, fusion, merge=merge, width=int(cfg.net.width), num_classes=len(cfg.data.classes))


def build_module(cfg: DictConfig) -> RPNModule:
    """The LightningModule of a composed ``train`` config."""
    from ragno.metrics import BEVAveragePrecision

    classes = tuple(cfg.data.classes)
    module = RPNModule(
        build_network(cfg),
        grid_from_config(cfg),
        loss=instantiate(cfg.loss),
        metric=lambda: BEVAveragePrecision(classes=classes),
        classes=classes,
        top_k=int(cfg.top_k),
        lr=float(cfg.optim.lr),
        weight_decay=float(cfg.optim.weight_decay),
        one_cycle=bool(cfg.optim.one_cycle),
        pct_start=float(cfg.optim.pct_start),
    )
    module.run_config = OmegaConf.to_container(cfg, resolve=True)
    return module

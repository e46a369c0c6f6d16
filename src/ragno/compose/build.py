"""Build the network and the LightningModule from a composed ``train`` config."""

from __future__ import annotations

from typing import Any

from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf
from torch import nn

from ragno.compose.module import RPNModule
from ragno.data.build import grid_from_config
from ragno.data.grid import BEVGrid
from ragno.errors import ConfigError
from ragno.models.heads import PRIOR
from ragno.models.losses import RPNLoss
from ragno.models.rpn import RAGNORPN, check_combination

#: ``optim.schedule`` choices (``RPNModule.configure_optimizers``); null: ``optim.one_cycle`` decides.
SCHEDULES = ("one_cycle", "step", "constant")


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


def _arch(cfg: DictConfig) -> DictConfig | None:
    """The ``arch`` node when it names another network (``_target_``), else None (R-AGNO-RPN; also
    checkpoints written before the ``arch`` group existed)."""
    node = cfg.get("arch")
    return node if isinstance(node, DictConfig) and node.get("_target_") is not None else None


def _encoder(cfg: DictConfig, grid: BEVGrid, name: str) -> nn.Module | None:
    encoder = _component(cfg.encoder, grid=grid)
    if getattr(encoder, "needs_grouped_points", False) and cfg.voxel.get("max_group") is None:
        raise ConfigError(f"encoder={name} needs each voxel's raw points: set voxel.max_group (e.g. voxel.max_group=32)")
    return encoder


def build_anchor_network(cfg: DictConfig) -> nn.Module:
    """The network of ``cfg.arch`` (e.g. ``arch=pointpillars``) on the config's encoder and grid.

    Raises:
        ConfigError: an image backbone or a fusion is chosen (the anchor networks are LiDAR-only), or
            there is no LiDAR encoder.
    """
    arch = _arch(cfg)
    assert arch is not None
    names = {g: cfg[g].get("name", "?") if cfg.get(g) is not None else "none" for g in ("backbone", "encoder", "fusion")}
    which = arch.get("name", "?")
    if names["backbone"] not in ("none", None):
        raise ConfigError(
            f"arch={which} is LiDAR-only: backbone={names['backbone']} would not be used; set backbone=none (model=pp_all does)"
        )
    if names["fusion"] not in ("none", None):
        raise ConfigError(f"arch={which} has no fusion: fusion={names['fusion']} would not be used; set fusion=none (model=pp_all does)")
    if names["encoder"] in ("none", None):
        raise ConfigError(f"arch={which} needs a LiDAR voxel encoder: set encoder=pfn (model=pp_all does) or encoder=ndt")
    grid = grid_from_config(cfg)
    encoder = _encoder(cfg, grid, names["encoder"])
    return _component(arch, encoder=encoder, grid=grid, classes=list(cfg.data.classes))


def build_network(cfg: DictConfig) -> nn.Module:
    """The network of the config: ``arch`` (``arch=pointpillars``) when it has a ``_target_``, else
    R-AGNO-RPN from backbone + encoder + fusion + merge, with matching channels.

    Raises:
        ConfigError: a combination that cannot work, naming the options.
    """
    if _arch(cfg) is not None:
        return build_anchor_network(cfg)
    names = {g: cfg[g].get("name", "?") for g in ("backbone", "encoder", "fusion")}
    modality = cfg.net.get("modality") if names["fusion"] == "none" else None
    check_combination(names["backbone"], names["encoder"], names["fusion"], modality)
    grid = grid_from_config(cfg)
    merge = _merge_op(cfg)
    backbone = _component(cfg.backbone, merge=merge)
    encoder = _encoder(cfg, grid, names["encoder"])
    fusion = _component(
        cfg.fusion,
        image_channels=getattr(backbone, "out_channels", 0),
        lidar_channels=getattr(encoder, "out_channels", 0),
        grid=grid,
    )
    if fusion is None:
        raise ConfigError(f"fusion={names['fusion']} has no _target_")
    return RAGNORPN(
        backbone, encoder, fusion, merge=merge, width=int(cfg.net.width), num_classes=len(cfg.data.classes),
        size=str(cfg.net.get("size", "linear")), prior=float(cfg.net.get("prior", PRIOR)),
        reg_merge=str(cfg.net.get("reg_merge", "same")), init=str(cfg.net.get("init", "default")),
    )


def build_module(cfg: DictConfig) -> RPNModule:
    """The LightningModule of a composed ``train`` config."""
    classes = tuple(cfg.data.classes)
    network = build_network(cfg)
    loss = instantiate(cfg.loss)
    _check_loss(network, loss, cfg)
    if isinstance(loss, RPNLoss):  # the loss compares sides in the code the regression head uses
        loss.size = str(cfg.net.get("size", "linear"))
    network, loss = with_refine(cfg, network, loss)
    frozen = _frozen(cfg)
    try:
        module = _rpn_module(cfg, network, loss, classes, frozen)
    except ValueError as e:  # a freeze= name the network does not have
        raise ConfigError(f"freeze={list(frozen)}: {e}") from None
    optim = cfg.optim
    schedule = optim.get("schedule")
    if schedule is not None and str(schedule) not in SCHEDULES:
        raise ConfigError(f"optim.schedule must be one of {', '.join(SCHEDULES)} (or null: optim.one_cycle decides), got {schedule!r}")
    # Set after construction: RPNModule.configure_optimizers reads them (None = optim.one_cycle's choice).
    module.schedule = None if schedule is None else str(schedule)
    module.step_epochs = int(optim.get("step_epochs", 15))
    module.gamma = float(optim.get("gamma", 0.8))
    if module.step_epochs < 1 or not 0.0 < module.gamma <= 1.0:
        raise ConfigError(f"optim.step_epochs must be >= 1 and optim.gamma in (0, 1], got {module.step_epochs}, {module.gamma}")
    module.run_config = OmegaConf.to_container(cfg, resolve=True)
    return module


def _rpn_module(cfg: DictConfig, network: nn.Module, loss: nn.Module, classes: tuple[str, ...], frozen: tuple[str, ...]) -> RPNModule:
    from ragno.evaluation.metrics import BEVAveragePrecision

    return RPNModule(
        network,
        grid_from_config(cfg),
        loss=loss,
        metric=lambda: BEVAveragePrecision(classes=classes),
        classes=classes,
        top_k=int(cfg.top_k),
        lr=float(cfg.optim.lr),
        weight_decay=float(cfg.optim.weight_decay),
        one_cycle=bool(cfg.optim.one_cycle),
        pct_start=float(cfg.optim.pct_start),
        frozen=frozen,
    )


def with_refine(cfg: DictConfig, network: nn.Module, loss: nn.Module) -> tuple[nn.Module, nn.Module]:
    """``refine``: the network and loss unchanged (refine=none), or wrapped with the second stage
    (``ragno.models.two_stage``, conf/refine/points.yaml)."""
    node = cfg.get("refine")
    if node is None or not node.get("_target_"):
        return network, loss
    from hydra.utils import get_class

    from ragno.models.refine import RefineLoss
    from ragno.models.two_stage import TwoStage, TwoStageLoss

    name = node.get("name", "?")
    if not isinstance(network, RAGNORPN):
        arch = cfg.arch.get("name", "?")
        raise ConfigError(f"refine={name} refines R-AGNO-RPN's proposals (arch=rpn), not {type(network).__name__} (arch={arch})")
    try:
        cls = get_class(str(node._target_))
    except Exception as e:  # noqa: BLE001 (hydra raises several kinds)
        raise ConfigError(f"refine._target_={node._target_} cannot be imported: {e}") from None
    boxes = node.get("mean_boxes")
    refiner = cls(
        classes=tuple(cfg.data.classes),
        context_channels=int(tuple(network.fusion.out_channels)[-1]) if bool(node.get("context", True)) else 0,
        num_points=int(node.get("num_points", 128)), margin=float(node.get("margin", 1.5)), width=int(node.get("width", 64)),
        heading_bins=int(node.get("heading_bins", 12)),
        mean_boxes=None if boxes is None else OmegaConf.to_container(boxes, resolve=True),
    )  # fmt: skip
    two = TwoStage(network, refiner, grid_from_config(cfg), top_k=int(cfg.top_k), jitter=int(node.get("jitter", 4)))
    return two, TwoStageLoss(loss, refiner, RefineLoss(fg_iou=float(node.get("fg_iou", 0.3))), weight=float(node.get("weight", 1.0)))


def _frozen(cfg: DictConfig) -> tuple[str, ...]:
    """``freeze``: the components that do not train (a list, or null / [] for none)."""
    value = cfg.get("freeze")
    if value is None:
        return ()
    items = [value] if isinstance(value, str) else list(value)
    return tuple(str(v) for v in items)


def _check_loss(network: nn.Module, loss: nn.Module, cfg: DictConfig) -> None:
    """Stop an anchor network with a heatmap loss (or the reverse), naming the options."""
    from ragno.models.pointpillars import AnchorLoss, PointPillars

    target = cfg.loss.get("_target_", "?")
    if isinstance(network, PointPillars) and not isinstance(loss, AnchorLoss):
        raise ConfigError(
            f"arch=pointpillars trains with loss._target_=ragno.models.pointpillars.AnchorLoss, got {target} "
            "(model=pp_all / pp_few set it)"
        )
    if isinstance(network, RAGNORPN) and isinstance(loss, AnchorLoss):
        raise ConfigError(f"loss._target_={target} needs an anchor network (arch=pointpillars), but arch builds R-AGNO-RPN")

"""R-AGNO-RPN assembled from its components (PAPER.md "Network").

    images --backbone--> image map --sample at main pixels--> image features [V, Ci] --+
    voxels --encoder--> LiDAR features [V, Cl] ---------------------------------------+--fusion-->
    BEV pyramid [out16, out8, out4] --classification head--> heatmap logits [B, C, NXo, NYo]
                                    --regression head-----> (dx, dy, s) [B, 3, NXo, NYo]

The model always returns raw predictions (``RPNOutput``); ``losses.RPNLoss`` and
``decode.decode`` are separate. The configurations of the paper:
Cam3D = backbone resnet18_fpn + encoder ndt + fusion concat; Cam = backbone resnet18_fpn + fusion
none (modality image); 3D = encoder ndt + fusion none (modality lidar).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor, nn

from ragno.data.grid import BEVGrid
from ragno.errors import ConfigError
from ragno.models.backbones import ResNet18FPN
from ragno.models.encoders import NDTEncoder, NoEncoder
from ragno.models.fpn import FPNCore
from ragno.models.fusion import ConcatFusion, LateFusion, NoFusion
from ragno.models.heads import PRIOR, ClassificationHead, RegressionHead
from ragno.models.merge import MergeFn
from ragno.models.mlp import VoxelBatchNorm
from ragno.models.sampling import sample_image_features
from ragno.structures import Batch

_ABSENT = (None, "none", "null")
#: ``net.reg_merge`` choices (``RAGNORPN``).
REG_MERGES = ("same", "heatmap", "mean")
#: ``net.init`` choices (``RAGNORPN``).
INITS = ("default", "legacy")
_BOTH = ("concat", "late")


@dataclass(frozen=True)
class RPNOutput:
    """Raw predictions on the output grid.

    Attributes:
        heatmap (Tensor[B, C, NXo, NYo]): class logits (sigmoid gives the score).
        regression (Tensor[B, 3, NXo, NYo]): dx, dy (object centre = cell centre - (dx, dy)) and
            the square's side s, in metres.
    """

    heatmap: Tensor
    regression: Tensor


def _absent(name: str | None) -> bool:
    return name is None or str(name).lower() in _ABSENT


def check_combination(backbone_name: str | None, encoder_name: str | None, fusion_name: str, modality: str | None = None) -> None:
    """Stop a combination of components that cannot work, naming the options and why.

    Args:
        backbone_name: image backbone choice ("resnet18_fpn", ..., "none").
        encoder_name: LiDAR encoder choice ("ndt", ..., "none").
        fusion_name: "concat", "late", "none" or a plugin's fusion (which only needs one modality).
        modality: fusion=none's modality ("image" | "lidar"); None: the one modality present.

    Raises:
        ConfigError: which options conflict.
    """
    no_img, no_lid = _absent(backbone_name), _absent(encoder_name)
    combo = f"backbone={backbone_name or 'none'} encoder={encoder_name or 'none'} fusion={fusion_name}"
    if no_img and no_lid:
        raise ConfigError(
            f"{combo}: the model has no input; choose an image backbone (backbone=resnet18_fpn) or a LiDAR encoder (encoder=ndt)"
        )
    if fusion_name in _BOTH:
        if no_img:
            raise ConfigError(
                f"{combo}: fusion={fusion_name} fuses image and LiDAR features but there is no image backbone; "
                "use backbone=resnet18_fpn, or fusion=none for the LiDAR-only (3D) model"
            )
        if no_lid:
            raise ConfigError(
                f"{combo}: fusion={fusion_name} fuses image and LiDAR features but there is no LiDAR encoder; "
                "use encoder=ndt, or fusion=none for the image-only (Cam) model"
            )
    elif fusion_name == "none":
        if modality is None:
            if not no_img and not no_lid:
                raise ConfigError(
                    f"{combo}: fusion=none passes one modality but both are given; set fusion.modality=image "
                    "(Cam) or fusion.modality=lidar (3D), or use fusion=concat"
                )
        elif modality == "image":
            if no_img:
                raise ConfigError(f"{combo} modality=image: the image features need an image backbone (backbone=resnet18_fpn)")
        elif modality == "lidar":
            if no_lid:
                raise ConfigError(f"{combo} modality=lidar: the LiDAR features need an encoder (encoder=ndt)")
        else:
            raise ConfigError(f"{combo}: fusion.modality must be 'image' or 'lidar', got {modality!r}")


def resolve_modality(backbone_name: str | None, encoder_name: str | None, modality: str | None = None) -> str:
    """fusion=none's modality: the one given, else the only modality present ("image" | "lidar")."""
    check_combination(backbone_name, encoder_name, "none", modality)
    if modality is not None:
        return modality
    return "lidar" if _absent(backbone_name) else "image"


def _match(module: nn.Module | None, role: str, modality: str, used: bool, channels: int, fusion: nn.Module) -> nn.Module | None:
    """``module`` when the fusion uses its ``modality`` (checked to be there and of the right width), else None."""
    if not used:
        return None
    if module is None:
        raise ConfigError(f"fusion {type(fusion).__name__} uses {modality} features but {role}=none")
    if module.out_channels != channels:
        raise ConfigError(f"{role} gives {module.out_channels} channels, fusion expects {modality.lower()}_channels={channels}")
    return module


class RAGNORPN(nn.Module):
    """The region proposal network: ``Batch`` -> ``RPNOutput``.

    Args:
        backbone: image branch (``images [B, 3, H, W], image_sizes [B, 2] -> Tensor[B, Ci, H, W]``,
            attribute ``out_channels``) or None. A backbone may also have ``sample(images,
            image_sizes, pixels, batch_index) -> Tensor[V, Ci]``, its map's bilinear samples at the
            main pixels, which the network then calls instead of sampling the whole map itself.
        encoder: per-voxel LiDAR encoder (``encoders.py`` contract) or None / ``NoEncoder``.
        fusion: per-voxel features -> BEV pyramid (``fusion.py`` contract).
        merge: the heads' merge op ("max", "softmax" or a callable).
        width: hidden channels of the heads (the paper: 64).
        num_classes: C, heatmap channels.
        size: how the regression head codes the side s ("linear": the paper; "log", ``heads.py``).
        prior: the classification head's starting score (``heads.PRIOR``).
        init: "default" (the FPN cores' top-down convolutions variance-preserving, the regression head
            starting at (0, 0, init_side): ``fpn.py``, ``heads.py``) or "legacy" (ragno's initialisation
            before the learning study, for measuring it: ``net.init=legacy``; with the per-voxel
            BatchNorms' former momentum 0.01, ``mlp.py``).
        reg_merge: how the regression head merges its scales: "same" (its own merge op, as the
            classification head: the paper's FPN head), "heatmap" (weights = softmax over the scales of
            the classification head's per-scale logits, max over classes, without gradient: the regression of the
            scale that sees the object), or "mean".

    A component the fusion does not use (the encoder under fusion=none modality=image) is left out
    of the model, so that it has no parameters without gradients; ``unused`` names it.
    """

    def __init__(
        self,
        backbone: nn.Module | None,
        encoder: nn.Module | None,
        fusion: nn.Module,
        merge: str | MergeFn = "softmax",
        width: int = 64,
        num_classes: int = 3,
        size: str = "linear",
        prior: float = PRIOR,
        reg_merge: str = "same",
        init: str = "default",
    ) -> None:
        super().__init__()
        if init not in INITS:
            raise ConfigError(f"net.init must be one of {', '.join(INITS)}, got {init!r}")
        if reg_merge not in REG_MERGES:
            raise ConfigError(f"net.reg_merge must be one of {', '.join(REG_MERGES)}, got {reg_merge!r}")
        self.reg_merge = reg_merge
        if isinstance(encoder, NoEncoder):
            encoder = None
        for attr in ("uses_image", "uses_lidar", "image_channels", "lidar_channels", "out_channels"):
            if not hasattr(fusion, attr):
                raise ConfigError(f"fusion {type(fusion).__name__} lacks attribute {attr!r} of the fusion contract (fusion.py)")
        self.unused: tuple[str, ...] = tuple(
            name
            for name, module, used in (("backbone", backbone, fusion.uses_image), ("encoder", encoder, fusion.uses_lidar))
            if module is not None and not used
        )
        self.backbone = _match(backbone, "backbone", "image", fusion.uses_image, fusion.image_channels, fusion)
        self.encoder = _match(encoder, "encoder", "LiDAR", fusion.uses_lidar, fusion.lidar_channels, fusion)
        self.fusion = fusion
        self.cls_head = ClassificationHead(fusion.out_channels, num_classes, hidden=width, merge=merge, prior=prior)
        self.reg_head = RegressionHead(fusion.out_channels, hidden=width, merge=merge, size=size)
        self.num_classes = num_classes
        if init == "legacy":
            for m in self.modules():
                if isinstance(m, FPNCore):
                    m.init_laterals("legacy")
                elif isinstance(m, VoxelBatchNorm):
                    m.momentum = 0.01
            self.reg_head.init_output(legacy=True)

    def forward(self, batch: Batch) -> RPNOutput:
        """Raw predictions for ``batch``: heatmap logits Tensor[B, C, NXo, NYo], regression Tensor[B, 3, NXo, NYo]."""
        return self.heads(self.pyramid(batch))

    def heads(self, pyramid: list[Tensor]) -> RPNOutput:
        """Both heads on a BEV pyramid (``pyramid``): heatmap logits and (dx, dy, s), merged per ``reg_merge``."""
        if self.reg_merge == "same":
            return RPNOutput(heatmap=self.cls_head(pyramid), regression=self.reg_head(pyramid))
        cls = torch.stack(self.cls_head.scales(pyramid))  # [S, B, C, H, W]
        reg = torch.stack(self.reg_head.scales(pyramid))  # [S, B, 3, H, W]
        if self.reg_merge == "mean":
            merged = reg.mean(dim=0)
        else:  # "heatmap": each scale's regression weighted by how sure that scale is of an object there
            w = torch.softmax(cls.detach().float().amax(dim=2, keepdim=True), dim=0).to(reg.dtype)
            merged = (w * reg).sum(dim=0)
        return RPNOutput(heatmap=self.cls_head.merge.fn(cls), regression=self.reg_head.finish(merged))

    def grad_components(self) -> dict[str, list[nn.Parameter]]:
        """The parameters of each part, for gradient norms per component (``module.component_grad_norms``):
        image_branch, encoder, fusion (per-voxel layers and merges), bev_core (the BEV FPN cores),
        cls_head, reg_head; parts the model does not have are left out."""
        core = [p for m in self.fusion.modules() if isinstance(m, FPNCore) for p in m.parameters()]
        in_core = {id(p) for p in core}
        parts = {
            "image_branch": list(self.backbone.parameters()) if self.backbone is not None else [],
            "encoder": list(self.encoder.parameters()) if self.encoder is not None else [],
            "fusion": [p for p in self.fusion.parameters() if id(p) not in in_core],
            "bev_core": core,
            "cls_head": list(self.cls_head.parameters()),
            "reg_head": list(self.reg_head.parameters()),
        }
        return {k: v for k, v in parts.items() if v}

    def pyramid(self, batch: Batch) -> list[Tensor]:
        """The BEV feature pyramid [out16, out8, out4] the heads read (``fusion.py`` contract)."""
        image_features = lidar_features = None
        if self.backbone is not None:
            sample = getattr(self.backbone, "sample", None)
            if callable(sample):  # the backbone reads its own map at the pixels (ResNet18FPN: without making it)
                image_features = sample(batch.images, batch.image_sizes, batch.main_pixels, batch.voxel_coords[:, 0])
            else:
                image_map = self.backbone(batch.images, batch.image_sizes)
                image_features = sample_image_features(image_map, batch.main_pixels, batch.voxel_coords[:, 0])
        if self.encoder is not None:
            lidar_features = self.encoder(batch)
        return self.fusion(image_features, lidar_features, batch.voxel_coords, batch.size)


def build_rpn(
    backbone: str | None = "resnet18_fpn",
    encoder: str | None = "ndt",
    fusion: str = "concat",
    merge: str | MergeFn = "softmax",
    width: int = 64,
    num_classes: int = 3,
    grid: BEVGrid | None = None,
    modality: str | None = None,
    layers: int = 2,
    weights: str | Path | None = None,
    base_stride: int = 4,
) -> RAGNORPN:
    """The built-in components by name, wired with matching channels.

    Args:
        backbone: "resnet18_fpn" or "none"; encoder: "ndt" or "none"; fusion: "concat", "none", "late".
        merge: every FPN head's merge op; width: w (the paper: 64); num_classes: C.
        grid: the BEV grid (default: the paper's 800 x 800, output stride 4).
        modality: fusion=none's modality (default: the one present).
        layers: linear layers of the encoder and of the fusion.
        weights: ImageNet resnet18 state-dict file for the backbone (optional).
        base_stride: the BEV core's Base reduction (4, the paper's; the grid's out_stride must equal it).
    """
    grid = grid or BEVGrid()
    check_combination(backbone, encoder, fusion, modality)
    if not _absent(backbone) and backbone != "resnet18_fpn":
        raise ConfigError(f"backbone option must be 'resnet18_fpn' or 'none', got {backbone!r}")
    if not _absent(encoder) and encoder != "ndt":
        raise ConfigError(f"encoder option must be 'ndt' or 'none', got {encoder!r}")
    if fusion == "none":
        modality = resolve_modality(backbone, encoder, modality)
        backbone = backbone if modality == "image" else None
        encoder = encoder if modality == "lidar" else None
    img = None if _absent(backbone) else ResNet18FPN(width, merge, weights)
    lid = None if _absent(encoder) else NDTEncoder(grid, width, layers)
    ci, cl = (img.out_channels if img else 0), (lid.out_channels if lid else 0)
    if fusion == "concat":
        fus: nn.Module = ConcatFusion(ci, cl, grid, width, layers, base_stride)
    elif fusion == "late":
        fus = LateFusion(ci, cl, grid, width, layers, base_stride)
    elif fusion == "none":
        fus = NoFusion(modality, ci or cl, grid, width, layers, base_stride=base_stride)  # type: ignore[arg-type]
    else:
        raise ConfigError(f"fusion option must be 'concat', 'none' or 'late', got {fusion!r}")
    return RAGNORPN(img, lid, fus, merge, width, num_classes)

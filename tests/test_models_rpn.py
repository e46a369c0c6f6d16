"""The assembled RPN: every configuration's shapes, gradients to every parameter, bad combinations."""

from __future__ import annotations

import pytest
import torch

from ragno.data.collate import collate
from ragno.data.grid import BEVGrid
from ragno.data.targets import build_targets
from ragno.data.voxelize import voxelize
from ragno.errors import ConfigError
from ragno.geometry import in_image, project
from ragno.models.backbones import ResNet18FPN
from ragno.models.encoders import NDTEncoder, NoEncoder
from ragno.models.fusion import ConcatFusion, NoFusion
from ragno.models.losses import RPNLoss
from ragno.models.rpn import RAGNORPN, RPNOutput, build_rpn, check_combination, resolve_modality
from ragno.structures import Batch, Boxes, FrameInfo, ProcessedSample, Sample

from factories import kitti_like_projection

GRID = BEVGrid(x_range=(0, 16), y_range=(-8, 8), cell=0.25)  # 64 x 64 cells, output 16 x 16
H, W = 64, 96


def make_batch(batch_size: int = 2, num_points: int = 1500, grid: BEVGrid = GRID) -> Batch:
    """Small labelled samples (image 64 x 96, points in view) through the real voxeliser, targets and collate."""
    items = []
    for i in range(batch_size):
        g = torch.Generator().manual_seed(i)
        x = 2 + (grid.x_range[1] - 2.01) * torch.rand(num_points, generator=g)
        y = (torch.rand(num_points, generator=g) - 0.5) * 1.8 * x.clamp(max=grid.y_range[1] - 0.01)
        z = -1.7 + 2.5 * torch.rand(num_points, generator=g)
        points = torch.stack([x, y, z, torch.rand(num_points, generator=g)], dim=1)
        P = kitti_like_projection(W, H, f=24.0)
        uv, depth = project(points[:, :3], P)
        keep = in_image(uv, depth, (H, W))
        boxes = Boxes.create(
            torch.tensor([[6.0 + i, 1.0, -0.9], [10.0, -2.0 - i, -0.8]]),
            torch.tensor([[3.9, 1.6, 1.5], [0.8, 0.6, 1.7]]),
            torch.tensor([0.3, 0.0]),
            torch.tensor([0, 1 + i % 2]),
        )
        sample = Sample(
            points=points[keep], layer=torch.zeros(int(keep.sum()), dtype=torch.long), num_layers=64,
            image=torch.randint(0, 256, (H, W, 3), generator=g, dtype=torch.uint8), lidar_to_image=P, boxes=boxes,
            dontcare=torch.zeros(0, 4), has_labels=True, info=FrameInfo(dataset="test", frame_id=f"{i:06d}"),
        )  # fmt: skip
        items.append(ProcessedSample(sample, voxelize(sample.points, P, grid), build_targets(boxes, grid, 3)))
    return collate(items)


CONFIGS = {
    "cam3d": dict(backbone="resnet18_fpn", encoder="ndt", fusion="concat"),
    "cam": dict(backbone="resnet18_fpn", encoder="none", fusion="none"),
    "3d": dict(backbone="none", encoder="ndt", fusion="none"),
    "late": dict(backbone="resnet18_fpn", encoder="ndt", fusion="late"),
}


@pytest.mark.parametrize("name", list(CONFIGS))
def test_shapes_and_gradients_reach_every_parameter(name: str) -> None:
    torch.manual_seed(0)
    batch = make_batch()
    model = build_rpn(**CONFIGS[name], merge="softmax", width=16, grid=GRID)
    out = model(batch)
    assert isinstance(out, RPNOutput)
    assert out.heatmap.shape == (2, 3, 16, 16) and out.regression.shape == (2, 3, 16, 16)
    loss = RPNLoss()(out, batch)
    assert loss.num_positive.item() == 4
    loss.total.backward()
    for pname, p in model.named_parameters():
        assert p.grad is not None, f"no gradient for {pname}"
        assert torch.isfinite(p.grad).all(), f"non-finite gradient for {pname}"
    assert (model.backbone is None) == (name == "3d")
    assert (model.encoder is None) == (name == "cam")


def test_max_merge_eval_single_sample_and_grid_not_divisible_by_32() -> None:
    grid = BEVGrid(x_range=(0, 12), y_range=(-6, 6), cell=0.25)  # 48 x 48 -> 12 x 12
    model = build_rpn(merge="max", width=8, grid=grid).eval()
    with torch.no_grad():
        out = model(make_batch(1, grid=grid))
    assert out.heatmap.shape == (1, 3, 12, 12)
    assert model.cls_head.merge.name == "max" and model.backbone.head.merge.name == "max"


def test_unused_encoder_is_left_out() -> None:
    model = RAGNORPN(ResNet18FPN(16), NDTEncoder(GRID, width=16), NoFusion("image", 16, GRID, width=16), width=16)
    assert model.encoder is None and model.unused == ("encoder",)
    assert all(not n.startswith("encoder") for n, _ in model.named_parameters())
    model = RAGNORPN(ResNet18FPN(16), NDTEncoder(GRID, width=16), NoFusion("lidar", 16, GRID, width=16), width=16)
    assert model.backbone is None and model.unused == ("backbone",)


def test_module_level_errors() -> None:
    with pytest.raises(ConfigError, match="uses LiDAR features but encoder=none"):
        RAGNORPN(None, NoEncoder(), NoFusion("lidar", 16, GRID, width=16), width=16)
    with pytest.raises(ConfigError, match="encoder gives 16 channels, fusion expects lidar_channels=8"):
        RAGNORPN(ResNet18FPN(16), NDTEncoder(GRID, 16), ConcatFusion(16, 8, GRID, 16), width=16)
    with pytest.raises(ConfigError, match="lacks attribute 'uses_image'"):
        RAGNORPN(None, None, torch.nn.Identity())
    with pytest.raises(ConfigError, match="voxel.out_stride=2 must equal net.base_stride=4"):
        build_rpn(grid=BEVGrid(x_range=(0, 16), y_range=(-8, 8), cell=0.25, out_stride=2))


@pytest.mark.parametrize(
    "backbone, encoder, fusion, modality, message",
    [
        ("none", "ndt", "concat", None, "fusion=concat fuses image and LiDAR features but there is no image backbone"),
        ("resnet18_fpn", "none", "concat", None, "fusion=concat fuses image and LiDAR features but there is no LiDAR encoder"),
        ("none", "ndt", "late", None, "backbone=none encoder=ndt fusion=late: fusion=late fuses"),
        ("resnet18_fpn", None, "late", None, "no LiDAR encoder"),
        ("none", "none", "none", None, "the model has no input"),
        ("resnet18_fpn", "ndt", "none", None, "both are given; set fusion.modality=image"),
        ("resnet18_fpn", "none", "none", "lidar", "modality=lidar: the LiDAR features need an encoder"),
        ("none", "ndt", "none", "image", "modality=image: the image features need an image backbone"),
        ("resnet18_fpn", "ndt", "none", "depth", "fusion.modality must be 'image' or 'lidar'"),
    ],
)
def test_check_combination_errors(backbone: str, encoder: str | None, fusion: str, modality: str | None, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        check_combination(backbone, encoder, fusion, modality)


def test_check_combination_valid() -> None:
    for backbone, encoder, fusion, modality in [
        ("resnet18_fpn", "ndt", "concat", None),
        ("resnet18_fpn", "ndt", "late", None),
        ("resnet18_fpn", "none", "none", None),
        ("none", "ndt", "none", None),
        ("resnet18_fpn", "ndt", "none", "image"),  # Cam preset with an encoder configured: unused
        ("none", "pointnet", "my_plugin_fusion", None),  # plugins' names are not judged
    ]:
        check_combination(backbone, encoder, fusion, modality)
    assert resolve_modality("resnet18_fpn", "none") == "image"
    assert resolve_modality(None, "ndt") == "lidar"
    assert resolve_modality("resnet18_fpn", "ndt", "lidar") == "lidar"


def test_build_rpn_unknown_names() -> None:
    with pytest.raises(ConfigError, match="backbone option must be 'resnet18_fpn' or 'none'"):
        build_rpn(backbone="vgg", grid=GRID, width=8)
    with pytest.raises(ConfigError, match="fusion option must be"):
        build_rpn(fusion="attention", grid=GRID, width=8)


def test_regression_merge_options() -> None:
    """net.reg_merge: "same" is the regression head's own merge; "mean" averages its scales;
    "heatmap" weights each scale by the softmax of the classification head's per-scale logits
    (max over classes); all keep the heatmap of the classification head's merge."""
    torch.manual_seed(0)
    batch = make_batch()
    lid = NDTEncoder(GRID, 8, 1)
    base = RAGNORPN(None, lid, NoFusion("lidar", 8, GRID, 8, 1), "softmax", 8, 3).eval()
    with torch.no_grad():
        pyr = base.pyramid(batch)
        cls = torch.stack(base.cls_head.scales(pyr))
        reg = torch.stack(base.reg_head.scales(pyr))
        same = base(batch)
        torch.testing.assert_close(same.regression, base.reg_head(pyr))
        for mode, expected in (
            ("mean", reg.mean(dim=0)),
            ("heatmap", (torch.softmax(cls.amax(dim=2, keepdim=True), dim=0) * reg).sum(dim=0)),
        ):
            net = RAGNORPN(None, lid, base.fusion, "softmax", 8, 3, reg_merge=mode).eval()
            net.load_state_dict(base.state_dict())
            out = net(batch)
            torch.testing.assert_close(out.heatmap, same.heatmap)
            torch.testing.assert_close(out.regression, expected)
    with pytest.raises(ConfigError, match="reg_merge"):
        RAGNORPN(None, lid, base.fusion, "softmax", 8, 3, reg_merge="median")


def test_grad_components_cover_every_parameter_once() -> None:
    from ragno.compose.module import component_grad_norms

    for name, kw in CONFIGS.items():
        net = build_rpn(**kw, width=8, grid=GRID)
        parts = net.grad_components()
        ids = [id(p) for ps in parts.values() for p in ps]
        assert len(ids) == len(set(ids)) and set(ids) == {id(p) for p in net.parameters()}, name
        assert ("image_branch" in parts) == (kw["backbone"] != "none") and "bev_core" in parts
        out = net(make_batch())
        RPNLoss()(out, make_batch()).total.backward()
        norms = component_grad_norms(net)
        total = torch.stack([p.grad.pow(2).sum() for p in net.parameters() if p.grad is not None]).sum().sqrt()
        torch.testing.assert_close(norms["total"], total)

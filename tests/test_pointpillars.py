"""The PointPillars baseline network (``arch=pointpillars``): shapes, gradients, the published
configuration's parameters, decode (targets decode to AP 1, on hand-made boxes and on every real
KITTI frame), the anchor loss (zero positives too), configs, build checks and the step schedule."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_module

from ragno.bench.model import random_batch
from ragno.compose.build import build_module, build_network
from ragno.data.grid import BEVGrid
from ragno.errors import ConfigError
from ragno.evaluation.metrics import BEVAveragePrecision
from ragno.models.anchors import assign
from ragno.models.pfn import PFNEncoder
from ragno.models.pointpillars import AnchorLoss, AnchorOutput, PillarBackbone, PointPillars, sigmoid_focal_loss
from ragno.structures import IGNORE, Boxes

CLASSES = ("Car", "Pedestrian", "Cyclist")
GRID = BEVGrid(x_range=(0.0, 32.0), y_range=(-16.0, 16.0), cell=0.5, out_stride=2)  # 64 x 64 pillars, 32 x 32 cells


def _compose(*overrides: str):
    with initialize_config_module("ragno.conf", version_base="1.3"):
        return compose("train", overrides=list(overrides))


def _net(grid: BEVGrid = GRID, width: int = 8) -> PointPillars:
    return PointPillars(PFNEncoder(grid, width=width), grid, CLASSES, width=width)


def _boxes(rows: list[tuple[float, float, float, float, int]]) -> Boxes:
    """Boxes (x, y, length, width, label), yaw 0."""
    t = torch.tensor([r[:4] for r in rows], dtype=torch.float32).reshape(-1, 4)
    size = torch.cat([t[:, 2:4], torch.full((len(rows), 1), 1.5)], dim=1)
    center = torch.cat([t[:, :2], torch.full((len(rows), 1), -1.0)], dim=1)
    return Boxes.create(center, size, torch.zeros(len(rows)), torch.tensor([r[4] for r in rows], dtype=torch.long))


def _batch(grid: BEVGrid = GRID, boxes: list[Boxes] | None = None, seed: int = 0):
    b = random_batch(grid, (16, 16), 500, 3, "cpu", seed=seed, max_group=8)
    if boxes is not None:
        b.boxes = boxes
    return b


def test_shapes_and_gradients() -> None:
    torch.manual_seed(0)
    net = _net()
    batch = _batch(boxes=[_boxes([(10.0, 2.0, 3.9, 1.6, 0), (20.0, -5.0, 0.8, 0.6, 1), (5.0, 8.0, 1.8, 0.6, 2)])])
    out = net(batch)
    assert isinstance(out, AnchorOutput)
    assert out.cls.shape == (1, 3, 32, 32) and out.box.shape == (1, 3, 3, 32, 32)
    loss = AnchorLoss()(out, batch)
    assert float(loss.num_positive) >= 3 and loss.total.requires_grad
    loss.total.backward()
    for name, p in net.named_parameters():
        assert p.grad is not None and bool(torch.isfinite(p.grad).all()), name
        assert float(p.grad.abs().sum()) > 0, name


def test_backbone_maps_and_padding_of_other_grids() -> None:
    bb = PillarBackbone(16, num_filters=(16, 32, 64), upsample_filters=(32, 32, 32))
    assert bb.total_stride == 8 and bb.out_stride == 2 and bb.out_channels == 96
    assert bb(torch.zeros(2, 16, 64, 40)).shape == (2, 96, 32, 20)
    # 100 x 100 pillars are not a multiple of 8: padded, then cropped back to 50 x 50 cells.
    grid = BEVGrid(x_range=(0.0, 50.0), y_range=(-25.0, 25.0), cell=0.5, out_stride=2)
    out = _net(grid)(_batch(grid))
    assert out.cls.shape == (1, 3, 50, 50)
    with pytest.raises(ConfigError, match="voxel.out_stride must be the head's stride 2"):
        _net(BEVGrid(x_range=(0.0, 32.0), y_range=(-16.0, 16.0), cell=0.5, out_stride=4))


def test_the_published_configuration() -> None:
    # OpenPCDet pointpillar.yaml / the paper: PFN 10 -> 64 (Linear without bias + BN), blocks
    # (1 + [3, 5, 5]) 3x3 convs of 64, 128, 256 channels, transposed convs to 128 each (k = s = 1, 2, 4).
    cfg = _compose("model=pp_all", "scale=paper")
    assert tuple(cfg.voxel.x_range) == (0.0, 49.92) and tuple(cfg.voxel.y_range) == (-24.96, 24.96) and cfg.voxel.cell == 0.16
    net = build_network(cfg)
    assert (net.grid.nx, net.grid.ny, net.grid.out_shape) == (312, 312, (156, 156))
    convs = 9 * (64 * 64 * 4 + 64 * 128 + 128 * 128 * 5 + 128 * 256 + 256 * 256 * 5)
    bns = 2 * (64 * 4 + 128 * 6 + 256 * 6) + 2 * 128 * 3
    deconvs = 64 * 128 * 1 + 128 * 128 * 4 + 256 * 128 * 16
    pfn = 10 * 64 + 2 * 64
    head = (384 + 1) * 3 + (384 + 1) * 9  # one anchor per class: 1 logit + (dx, dy, ds)
    parts = {k: sum(p.numel() for p in m.parameters()) for k, m in net.named_children()}
    assert parts == {"encoder": pfn, "backbone": convs + bns + deconvs, "cls_head": (384 + 1) * 3, "box_head": (384 + 1) * 9}
    assert sum(parts.values()) == pfn + convs + bns + deconvs + head == 4_811_788
    sides = net.anchors.sides.tolist()
    assert sides == pytest.approx([math.hypot(1.6, 3.9), math.hypot(0.6, 0.8), math.hypot(0.6, 1.76)])
    assert net.anchors.matched.tolist() == pytest.approx([0.6, 0.5, 0.5])
    assert net.anchors.unmatched.tolist() == pytest.approx([0.45, 0.35, 0.35])


def test_decoded_targets_give_ap_one() -> None:
    # Logits +20 at positive anchors (-20 elsewhere) and the assignment's own regression targets
    # decode back to the ground-truth squares: every box found once (NMS removes the duplicates);
    # min_score 0.5 leaves out the negatives (they would fill top_k with scores ~0).
    net = PointPillars(PFNEncoder(GRID, width=8), GRID, CLASSES, width=8, min_score=0.5)
    boxes = [
        _boxes([(10.0, 2.0, 3.9, 1.6, 0), (20.0, -5.0, 0.8, 0.6, 1), (5.3, 8.1, 1.8, 0.6, 2), (14.0, 2.0, 3.9, 1.6, 0)]),
        _boxes([(25.0, 10.0, 4.5, 1.8, 0), (3.0, -3.0, 0.6, 0.6, 1), (8.0, 0.0, 2.0, 2.0, IGNORE)]),
    ]
    anchors = net.anchors
    t = assign(anchors, boxes)
    B, A, (H, W) = 2, anchors.num_types, anchors.shape
    cls = torch.where(t.positive, 20.0, -20.0).view(B, A, H, W)
    box = t.regression.view(B, A, H, W, 3).permute(0, 1, 4, 2, 3)
    props = net.decode(AnchorOutput(cls, box, anchors), GRID, top_k=20)
    assert [len(p) for p in props] == [4, 2]
    for p, b in zip(props, boxes):
        real = b.label != IGNORE
        got = sorted(zip(p.center[:, 0].tolist(), p.center[:, 1].tolist(), p.side.tolist(), p.label.tolist()))
        want = sorted(zip(b.center[real, 0].tolist(), b.center[real, 1].tolist(), b.diagonal[real].tolist(), b.label[real].tolist()))
        for g, w in zip(got, want):
            assert g == pytest.approx(w, abs=1e-4)
    metric = BEVAveragePrecision(classes=CLASSES)
    metric.update(props, boxes, [torch.zeros(0, 4)] * 2, torch.eye(3, 4).repeat(2, 1, 1))
    ap = metric.compute()
    assert all(float(ap[f"AP/{c}"]) == pytest.approx(1.0) for c in CLASSES)
    # top_k and the score order.
    one = net.decode(AnchorOutput(cls, box, anchors), GRID, top_k=1)
    assert [len(p) for p in one] == [1, 1]


def test_decode_suppresses_overlaps_within_a_class_only() -> None:
    net = _net()
    anchors = net.anchors
    A, (H, W) = anchors.num_types, anchors.shape
    cls = torch.full((1, A, H, W), -20.0)
    cls[0, 0, 10, 10], cls[0, 0, 10, 11] = 5.0, 4.0  # two Car anchors 1 m apart: IoU ~0.62 > 0.5
    cls[0, 1, 10, 10] = 3.0  # a Pedestrian anchor at the same cell: another class, kept
    props = net.decode(AnchorOutput(cls, torch.zeros(1, A, 3, H, W), anchors), GRID, top_k=20)[0]
    assert props.label.tolist()[:2] == [0, 1] and props.score[0] > props.score[1] > props.score[2]
    assert len(props) == 20 and int((props.label == 0).sum()) < 20  # low scores fill the rest
    x0, y0 = float(anchors.x[10]), float(anchors.y[10])
    assert props.center[0].tolist() == pytest.approx([x0, y0]) and float(props.side[0]) == pytest.approx(math.hypot(1.6, 3.9))
    # The second Car anchor (score sigmoid(4)) was suppressed by the first.
    assert not any(abs(float(s) - torch.sigmoid(torch.tensor(4.0)).item()) < 1e-6 for s in props.score)


def test_loss_with_zero_positives_and_by_hand() -> None:
    net = _net()
    batch = _batch(boxes=[Boxes.empty()])
    out = net(batch)
    loss = AnchorLoss()(out, batch)
    assert float(loss.num_positive) == 0 and float(loss.reg.detach()) == 0.0
    # Every anchor is a negative: the focal loss summed over all of them, divided by max(0, 1) = 1.
    expected = sigmoid_focal_loss(out.cls, torch.zeros_like(out.cls)).sum()
    torch.testing.assert_close(loss.cls, expected)
    loss.total.backward()
    assert all(p.grad is None or bool(torch.isfinite(p.grad).all()) for p in net.parameters())
    # Focal loss values: p = 0.5, target 1 -> 0.25 * 0.25 * log 2; target 0 -> 0.75 * 0.25 * log 2.
    fl = sigmoid_focal_loss(torch.zeros(2), torch.tensor([1.0, 0.0]))
    torch.testing.assert_close(fl, torch.tensor([0.0625, 0.1875]) * math.log(2))
    with pytest.raises(ConfigError, match="anchor network"):
        AnchorLoss()(object(), batch)  # type: ignore[arg-type]


def _cpu_scale():
    from pathlib import Path

    from omegaconf import OmegaConf

    import ragno

    return OmegaConf.load(Path(ragno.__file__).parent / "conf" / "scale" / "cpu.yaml")


def test_presets_compose_and_build() -> None:
    for preset, trim in (("pp_all", "NoTrim"), ("pp_few", "LayerTrim")):
        cfg = _compose(f"model={preset}")
        assert cfg.arch.name == "pointpillars" and cfg.encoder.name == "pfn" and cfg.backbone.name == "none"
        assert cfg.trim._target_.endswith(trim) and cfg.voxel.out_stride == 2 and cfg.voxel.max_group == 32
        # PP's own 0.25 m CPU pillars; the CPU scale's epochs, as every preset.
        assert cfg.trainer.max_epochs == _cpu_scale().trainer.max_epochs and cfg.voxel.cell == 0.25
        module = build_module(cfg)
        assert isinstance(module.model, PointPillars) and isinstance(module.loss, AnchorLoss)
        assert module.schedule == "step" and module.step_epochs == 1
    paper = _compose("model=pp_all", "data=kitti")
    assert (paper.optim.lr, paper.optim.step_epochs, paper.optim.gamma, paper.trainer.max_epochs) == (2e-4, 15, 0.8, 160)
    assert paper.voxel.cell == 0.16 and paper.data.loader.batch_size == 2 and paper.arch.bn_momentum == 0.01
    # scale=cpu on KITTI gives the CPU recipe; overrides win; uniform trimming and nuScenes compose.
    assert _compose("model=pp_all", "data=kitti", "scale=cpu").voxel.cell == 0.25
    assert _compose("model=pp_all", "data=kitti", "voxel.cell=0.2").voxel.cell == 0.2
    assert _compose("model=pp_few", "trim=uniform").trim._target_.endswith("UniformTrim")
    assert _compose("model=pp_all", "data=nuscenes").voxel.cell == 0.16


def test_build_refuses_what_cannot_work() -> None:
    with pytest.raises(ConfigError, match="arch=pointpillars is LiDAR-only: backbone=resnet18_fpn"):
        build_network(_compose("model=cam_few", "arch=pointpillars"))
    with pytest.raises(ConfigError, match="needs a LiDAR voxel encoder"):
        build_network(_compose("model=pp_all", "encoder=none"))
    with pytest.raises(ConfigError, match="AnchorLoss"):
        build_module(_compose("model=3d_all", "arch=pointpillars", "voxel.out_stride=2"))
    with pytest.raises(ConfigError, match="needs an anchor network"):
        build_module(_compose("model=3d_all", "loss._target_=ragno.models.pointpillars.AnchorLoss"))
    # Any voxel encoder works in the PP network (NDT features instead of the PFN).
    net = build_network(_compose("model=pp_all", "encoder=ndt", "net.width=8"))
    assert type(net.encoder).__name__ == "NDTEncoder"


def test_step_schedule_and_the_one_cycle_default() -> None:
    cfg = _compose("model=pp_all", "net.width=8", "optim.step_epochs=3", "optim.gamma=0.5")
    module = build_module(cfg)
    opt = module.configure_optimizers()
    sched = opt["lr_scheduler"]["scheduler"]
    assert isinstance(sched, torch.optim.lr_scheduler.StepLR) and opt["lr_scheduler"]["interval"] == "epoch"
    assert (sched.step_size, sched.gamma) == (3, 0.5)
    lrs = []
    for _ in range(7):
        lrs.append(opt["optimizer"].param_groups[0]["lr"])
        opt["optimizer"].step()
        sched.step()
    assert lrs == pytest.approx([2e-3] * 3 + [1e-3] * 3 + [5e-4])
    assert module.configure_optimizers()["optimizer"].param_groups[0]["weight_decay"] == 1e-4
    rpn = build_module(_compose("model=3d_all", "net.width=8"))
    assert rpn.schedule is None and rpn.one_cycle  # optim.one_cycle decides, as before
    const = build_module(_compose("model=3d_all", "net.width=8", "optim.one_cycle=false"))
    assert isinstance(const.configure_optimizers(), torch.optim.Adam)
    with pytest.raises(ConfigError, match="optim.schedule must be one of"):
        build_module(_compose("model=3d_all", "optim.schedule=cosine"))


def test_decoded_targets_give_ap_one_on_real_kitti(kitti_root: Path, tmp_path: Path) -> None:
    # Every real KITTI frame under $RAGNO_REAL_DATA, through the pipeline and the PP paper grid:
    # the perfect logits of the anchor assignment decode (squares, NMS) to AP 1 for every class
    # present, as validation scores them (class boxes centred off the grid ignored).
    from ragno.compose.module import boxes_on_grid
    from ragno.data.build import build_dataset, grid_from_config
    from ragno.data.collate import collate

    from factories import all_kitti_frames_split

    split = all_kitti_frames_split(kitti_root, tmp_path)
    cfg = _compose("model=pp_all", "data=kitti", f"data.root={kitti_root}", f"data.splits.val={split}", "arch.min_score=0.5")
    net, grid = build_network(cfg), grid_from_config(cfg)
    ds = build_dataset(cfg, "val", train=False)
    metric = BEVAveragePrecision(classes=tuple(cfg.data.classes))
    objects = 0
    for i in range(len(ds)):
        b = collate([ds[i]])
        t = assign(net.anchors, b.boxes)
        A, (H, W) = net.anchors.num_types, net.anchors.shape
        cls = torch.where(t.positive, 20.0, -20.0).view(1, A, H, W)
        box = t.regression.view(1, A, H, W, 3).permute(0, 1, 4, 2, 3)
        props = net.decode(AnchorOutput(cls, box, net.anchors), grid, top_k=int(cfg.top_k))
        gt = boxes_on_grid(b.boxes, grid)
        metric.update(props, gt, b.dontcare, b.lidar_to_image)
        objects += int((gt[0].label >= 0).sum())
    assert objects > 0
    ap = {k: float(v) for k, v in metric.compute().items()}
    present = {k: v for k, v in ap.items() if k.startswith("AP/") and v == v}
    assert present and all(v == pytest.approx(1.0) for v in present.values()), ap

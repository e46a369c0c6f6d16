"""PointPillars with yaw (``model=pp_rot``, ragno.models.pointpillars_rot): anchors, box coding,
direction, rotated-IoU assignment, the sin difference, rotated NMS, decoded targets, the published
configuration's layer sizes, and a few frames fitted."""

from __future__ import annotations

import math

import lightning as L
import pytest
import torch
from hydra import compose, initialize_config_module

from ragno.bench.model import random_batch
from ragno.compose.build import build_module, build_network
from ragno.compose.module import RPNModule
from ragno.data.grid import BEVGrid
from ragno.evaluation.kitti_bev import paired_iou_3d
from ragno.models.pfn import PFNEncoder
from ragno.models.pointpillars_rot import (
    DIR_OFFSET,
    PointPillarsRot,
    RotAnchorLoss,
    RotAnchorOutput,
    assign_rotated,
    decode_boxes,
    direction_target,
    encode_boxes,
    make_rot_anchors,
    rotated_nms,
    sin_difference,
)
from ragno.structures import IGNORE, Boxes

CLASSES = ("Car", "Pedestrian", "Cyclist")
GRID = BEVGrid(x_range=(0.0, 32.0), y_range=(-16.0, 16.0), cell=0.5, out_stride=2)  # 64 x 64 pillars, 32 x 32 cells of 1 m


def _compose(*overrides: str):
    with initialize_config_module("ragno.conf", version_base="1.3"):
        return compose("train", overrides=list(overrides))


def boxes(*rows: tuple[float, ...]) -> Boxes:
    """rows of (x, y, z, l, w, h, yaw, label)."""
    t = torch.tensor(rows, dtype=torch.float32).reshape(-1, 8)
    return Boxes.create(t[:, :3], t[:, 3:6], t[:, 6], t[:, 7].long())


def test_anchors_two_turns_per_class_and_cell():
    a = make_rot_anchors(GRID, CLASSES)
    H, W = GRID.out_shape
    assert a.boxes.shape == (6 * H * W, 7) and a.type_label.tolist() == [0, 0, 1, 1, 2, 2]
    first = a.boxes.view(6, H, W, 7)[:, 0, 0]
    assert first[:, 6].tolist() == pytest.approx([0, math.pi / 2] * 3)
    assert first[0, 2] == pytest.approx(-1.78 + 1.56 / 2) and first[2, 2] == pytest.approx(-0.6 + 1.73 / 2)
    assert first[0, :2].tolist() == pytest.approx([0.5, -15.5])  # the first output cell's centre
    assert a.matched.tolist() == pytest.approx([0.6, 0.6, 0.5, 0.5, 0.5, 0.5])


def test_encode_decode_round_trip_and_direction():
    g = torch.Generator().manual_seed(0)
    anchors = make_rot_anchors(GRID, CLASSES).boxes[torch.randint(0, 6144, (100,), generator=g)]
    gt = anchors + torch.randn(100, 7, generator=g) * torch.tensor([1, 1, 0.2, 0.3, 0.2, 0.1, 1.0])
    gt[:, 3:6] = gt[:, 3:6].abs() + 0.2
    assert torch.allclose(decode_boxes(encode_boxes(gt, anchors), anchors), gt, atol=1e-4)
    # direction bins of 180 degrees starting at DIR_OFFSET (45 degrees)
    yaw = torch.tensor([0.0, math.pi / 2, math.pi, -math.pi / 2, DIR_OFFSET + 1e-3, DIR_OFFSET - 1e-3])
    assert direction_target(yaw).tolist() == [1, 0, 0, 1, 0, 1]


def test_sin_difference_forgives_a_half_turn():
    p = torch.tensor([[0.1, 0.2, 0.0, 0.0, 0.0, 0.0, 0.3]])
    t = p.clone()
    t[0, 6] += math.pi
    a, b = sin_difference(p, t)
    assert torch.allclose(a, b, atol=1e-6)
    t[0, 6] = 0.3 + 0.5
    a, b = sin_difference(p, t)
    assert float((a - b)[0, 6]) == pytest.approx(math.sin(-0.5), abs=1e-6)


def test_assignment_by_rotated_iou():
    a = make_rot_anchors(GRID, CLASSES)
    H, W = GRID.out_shape
    # a car on the cell centre (10.5, 0.5), along x (the 0-degree anchor), and a car turned 90 degrees at (20.5, 5.5);
    # an IGNORE box at (5.5, -8.5) and nothing else
    b = boxes((10.5, 0.5, -1.0, 3.9, 1.6, 1.56, 0.0, 0), (20.5, 5.5, -1.0, 3.9, 1.6, 1.56, math.pi / 2, 0),
              (5.5, -8.5, -1.0, 3.9, 1.6, 1.56, 0.0, IGNORE))  # fmt: skip
    t = assign_rotated(a, [b])

    def anchor(k: int, x: float, y: float) -> int:
        ix, iy = int(x - GRID.x_range[0]), int(y - GRID.y_range[0])
        return k * H * W + ix * W + iy

    assert bool(t.positive[0, anchor(0, 10.5, 0.5)]) and not bool(t.positive[0, anchor(1, 10.5, 0.5)])
    assert bool(t.positive[0, anchor(1, 20.5, 5.5)]) and not bool(t.positive[0, anchor(0, 20.5, 5.5)])
    assert not t.positive[0, 2 * H * W :].any()  # pedestrian and cyclist anchors never match a car
    assert not bool(t.negative[0, anchor(0, 5.5, -8.5)]) and not bool(t.positive[0, anchor(0, 5.5, -8.5)])
    assert bool(t.negative[0, anchor(0, 30.5, 10.5)])
    assert torch.allclose(t.regression[0, anchor(0, 10.5, 0.5)], torch.tensor([0.0, 0.0, (-1.0 - (-1.0)) / 1.56, 0, 0, 0, 0]), atol=1e-5)
    assert int(t.direction[0, anchor(1, 20.5, 5.5)]) == 0


def test_rotated_nms_suppresses_within_a_class_only():
    bx = torch.tensor([[[0, 0, 0, 4, 2, 1.5, 0.3], [0.3, 0, 0, 4, 2, 1.5, 0.35], [0.3, 0, 0, 4, 2, 1.5, 0.35], [0, 0, 0, 4, 2, 1.5, 1.87]]])
    scores = torch.tensor([[0.9, 0.8, 0.7, 0.6]])
    labels = torch.tensor([[0, 0, 1, 0]])
    keep = rotated_nms(bx, scores, 0.5, valid=torch.ones(1, 4, dtype=torch.bool), labels=labels)
    # 1 overlaps 0 (suppressed); 2 is of another class; 3 is 0 turned 90 degrees: IoU about 0.33 < 0.5
    assert keep.tolist() == [[True, False, True, True]]
    keep = rotated_nms(bx, scores, 0.01, valid=torch.ones(1, 4, dtype=torch.bool), labels=labels)
    assert keep.tolist() == [[True, False, True, False]]


def _net(width: int = 8, **kw) -> PointPillarsRot:
    return PointPillarsRot(PFNEncoder(GRID, width=width), GRID, CLASSES, width=width, **kw)


def test_decoded_targets_give_the_boxes_back():
    """Logits +20 at positive anchors, the assignment's residuals and directions: decode gives every box once."""
    net = _net(min_score=0.5)
    b = [boxes((10.3, 0.4, -0.9, 4.2, 1.8, 1.5, 0.4, 0), (20.5, 5.5, -1.0, 3.9, 1.6, 1.56, -2.0, 0),
               (6.0, -6.0, -0.7, 0.8, 0.7, 1.8, 2.5, 1)),
         boxes((25.0, 10.0, -0.8, 1.8, 0.6, 1.7, -0.7, 2))]  # fmt: skip
    a = net.anchors
    t = assign_rotated(a, b)
    B, T, C, (H, W) = 2, a.num_types, 3, a.shape
    label = a.per_anchor(a.type_label)
    cls = torch.full((B, T * H * W, C), -20.0)
    cls[t.positive] = torch.where(torch.nn.functional.one_hot(label, C)[None].expand(B, -1, -1)[t.positive].bool(), 20.0, -20.0)
    cls = cls.view(B, T, H, W, C).permute(0, 1, 4, 2, 3)
    box = t.regression.view(B, T, H, W, 7).permute(0, 1, 4, 2, 3)
    d = torch.nn.functional.one_hot(t.direction, 2).float().mul(20).view(B, T, H, W, 2).permute(0, 1, 4, 2, 3)
    props = net.decode(RotAnchorOutput(cls, box, d, a), GRID, top_k=20)
    assert [len(p) for p in props] == [3, 1]
    for p, want in zip(props, b):
        gt = torch.cat([want.center, want.size, want.yaw[:, None]], 1)
        iou = torch.stack([paired_iou_3d(p.box[i : i + 1].repeat(len(gt), 1), gt) for i in range(len(p))])  # [P, G]
        assert bool((iou.max(0).values > 0.999).all())  # every box found, its heading's direction too:
        for i, g in enumerate(iou.argmax(1).tolist()):
            dyaw = torch.atan2(torch.sin(p.box[i, 6] - gt[g, 6]), torch.cos(p.box[i, 6] - gt[g, 6]))
            assert abs(float(dyaw)) < 1e-4 and int(p.label[i]) == int(want.label[g])


def test_the_published_configuration():
    # OpenPCDet pointpillar.yaml: PP_all's PFN and backbone, AnchorHeadSingle with 6 anchors per cell:
    # conv_cls 384 -> 6 x 3, conv_box 384 -> 6 x 7, conv_dir_cls 384 -> 6 x 2 (1x1, with bias).
    cfg = _compose("model=pp_rot", "scale=paper")
    net = build_network(cfg)
    assert isinstance(net, PointPillarsRot) and (net.grid.nx, net.grid.out_shape) == (312, (156, 156))
    parts = {k: sum(p.numel() for p in m.parameters()) for k, m in net.named_children()}
    pp_all_body = 4_811_788 - (384 + 1) * 12  # PP_all's encoder and backbone (tests/test_pointpillars.py)
    assert parts["cls_head"] == 385 * 18 and parts["box_head"] == 385 * 42 and parts["dir_head"] == 385 * 12
    assert parts["encoder"] + parts["backbone"] == pp_all_body
    assert sum(parts.values()) == pp_all_body + 385 * 72 == 4_834_888
    assert net.nms_iou == 0.01 and cfg.sampling.enabled and cfg.preset == "PP_rot"
    module = build_module(_compose("model=pp_rot", "scale=cpu"))
    assert isinstance(module.loss, RotAnchorLoss) and isinstance(module.model, PointPillarsRot)


def test_a_few_frames_fitted():
    L.seed_everything(0)
    grid = BEVGrid(x_range=(0.0, 32.0), y_range=(-16.0, 16.0), cell=0.5, out_stride=2)
    batch = random_batch(grid, (16, 16), 2000, 3, "cpu", seed=0, max_group=8)
    batch.boxes = [boxes((10.3, 0.4, -0.9, 4.2, 1.8, 1.5, 0.4, 0), (20.5, 5.5, -1.0, 3.9, 1.6, 1.56, -2.0, 0),
                         (6.0, -6.0, -0.7, 0.8, 0.7, 1.8, 2.5, 1))] * batch.size  # fmt: skip
    net = PointPillarsRot(PFNEncoder(grid, width=16), grid, CLASSES, width=16, bn_momentum=0.1)
    loss_fn = RotAnchorLoss()
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    first = None
    for _ in range(60):
        loss = loss_fn(net(batch), batch)
        first = first if first is not None else float(loss.total.detach())
        opt.zero_grad()
        loss.total.backward()
        opt.step()
    assert float(loss.total.detach()) < 0.2 * first
    net.eval()
    module = RPNModule(net, grid, loss=loss_fn)
    with torch.no_grad():
        props = module.propose(net(batch), top_k=5)
    gt = torch.cat([batch.boxes[0].center, batch.boxes[0].size, batch.boxes[0].yaw[:, None]], 1)
    best = torch.stack([paired_iou_3d(props[0].box[i : i + 1].repeat(3, 1), gt) for i in range(len(props[0]))]).max(0).values
    assert bool((best > 0.5).all()), best

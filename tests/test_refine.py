"""The second stage (ragno.models.refine): point gathering, box coding, assignment, losses, and an
overfit of the stage alone on boxes made of points."""

from __future__ import annotations

import math

import pytest
import torch

from ragno.errors import ConfigError
from ragno.evaluation.kitti_bev import paired_iou_3d
from ragno.models.refine import PointRefiner, RefineLoss, RefineOutput, RoIs, assign, gather_points, jitter_rois
from ragno.structures import IGNORE, Boxes

CLASSES = ("Car", "Pedestrian", "Cyclist")


def rois(*rows: tuple[float, float, float, int, int], score: float = 0.5) -> RoIs:
    """rows of (cx, cy, side, label, sample)."""
    t = torch.tensor(rows, dtype=torch.float32).reshape(-1, 5)
    return RoIs(t[:, :2], t[:, 2], torch.full((t.shape[0],), score), t[:, 3].long(), t[:, 4].long())


def test_gather_points_takes_the_points_inside_of_the_own_sample():
    pts = torch.tensor([[0.1, 0.2, 0.0, 0.5], [0.9, -0.9, 1.0, 0.1], [1.5, 0.0, 0.0, 0.0],  # sample 0
                        [0.0, 0.0, 2.0, 0.9], [5.0, 5.0, 0.0, 0.0]])  # sample 1  # fmt: skip
    smp = torch.tensor([0, 0, 0, 1, 1])
    r = rois((0, 0, 2, 0, 0), (0, 0, 2, 0, 1), (5, 5, 1, 1, 1), (20, 20, 1, 0, 0))
    picked, valid, count = gather_points(pts, smp, r, r.side / 2, num=4)
    assert count.tolist() == [2, 1, 1, 0]
    assert valid.sum(1).tolist() == [2, 1, 1, 0]
    got0 = {tuple(p.tolist()) for p in picked[0][valid[0]]}
    assert got0 == {tuple(pts[0].tolist()), tuple(pts[1].tolist())}
    assert picked[1][valid[1]].tolist() == [pts[3].tolist()]
    assert picked[2][valid[2]].tolist() == [pts[4].tolist()]
    # more points than num: num of them, all inside; a generator makes the draw repeatable
    many = torch.cat([torch.rand(500, 2) * 2 - 1, torch.zeros(500, 2)], 1)
    one = rois((0, 0, 1, 0, 0))
    a = gather_points(many, torch.zeros(500, dtype=torch.long), one, one.side / 2, 16, torch.Generator().manual_seed(0))
    b = gather_points(many, torch.zeros(500, dtype=torch.long), one, one.side / 2, 16, torch.Generator().manual_seed(0))
    assert a[1].all() and (a[0][0, :, :2].abs() <= 0.5).all() and torch.equal(a[0], b[0])
    assert int(a[2]) == int(((many[:, :2].abs() <= 0.5).all(1)).sum())
    empty = gather_points(torch.zeros(0, 4), torch.zeros(0, dtype=torch.long), one, one.side / 2, 8)
    assert empty[0].shape == (1, 8, 4) and not empty[1].any()


def test_gather_points_counts_and_keeps_exactly_the_points_inside():
    """Against brute force: points over +-80 m (negative coordinates too), three samples, overlapping squares."""
    g = torch.Generator().manual_seed(0)
    pts = torch.cat([(torch.rand(20000, 2, generator=g) - 0.5) * 160, torch.rand(20000, 2, generator=g)], 1)
    smp = torch.randint(0, 3, (20000,), generator=g)
    n = 30
    r = RoIs((torch.rand(n, 2, generator=g) - 0.5) * 100, 0.5 + 6 * torch.rand(n, generator=g), torch.ones(n),
             torch.zeros(n, dtype=torch.long), torch.randint(0, 3, (n,), generator=g))  # fmt: skip
    half = r.side * 0.75
    inside = ((pts[None, :, :2] - r.center[:, None]).abs() <= half[:, None, None]).all(-1) & (smp[None] == r.sample[:, None])
    picked, valid, count = gather_points(pts, smp, r, half, num=8, generator=torch.Generator().manual_seed(1))
    assert count.tolist() == inside.sum(1).tolist() and int(count.max()) > 8 and int(count.min()) < 8
    assert valid.sum(1).tolist() == inside.sum(1).clamp(max=8).tolist()
    for i in range(n):  # each RoI's picks are distinct points of its own inside set
        mine = {tuple(p) for p in pts[inside[i]].tolist()}
        got = [tuple(p) for p in picked[i][valid[i]].tolist()]
        assert len(set(got)) == len(got) and set(got) <= mine


def one_hot_output(refiner: PointRefiner, r: RoIs, center, size, yaw) -> RefineOutput:
    res, b, binres, direction = refiner.encode(r, center, size, yaw)
    nb = refiner.heading_bins
    logits = torch.nn.functional.one_hot(b, nb).float() * 10
    binr = binres[:, None].expand(-1, nb).clone()
    return RefineOutput(r, res, logits, binr, direction * 20 - 10, torch.zeros(len(r)), torch.zeros(len(r), dtype=torch.long))


def test_encode_then_decode_gives_the_box_back():
    refiner = PointRefiner(CLASSES)
    g = torch.Generator().manual_seed(3)
    n = 200
    r = RoIs(torch.randn(n, 2, generator=g) * 10, torch.rand(n, generator=g) * 4 + 1, torch.rand(n, generator=g),
             torch.randint(0, 3, (n,), generator=g), torch.zeros(n, dtype=torch.long))  # fmt: skip
    center = torch.cat([r.center + torch.randn(n, 2, generator=g), torch.randn(n, 1, generator=g) - 1], 1)
    size = torch.rand(n, 3, generator=g) * 4 + 0.3
    yaw = (torch.rand(n, generator=g) * 2 - 1) * math.pi
    yaw[:4] = torch.tensor([0.0, math.pi / 2, math.pi - 1e-4, -math.pi + 1e-4])
    c, s, y = refiner.decode(one_hot_output(refiner, r, center, size, yaw))
    assert torch.allclose(c, center, atol=1e-4) and torch.allclose(s, size, rtol=1e-4)
    d = torch.atan2(torch.sin(y - yaw), torch.cos(y - yaw))
    assert d.abs().max() < 1e-4
    assert (y > -math.pi - 1e-6).all() and (y <= math.pi + 1e-6).all()


def test_heading_targets():
    refiner = PointRefiner(CLASSES, heading_bins=4)  # bins of 45 degrees over [0, 180)
    r = rois((0, 0, 4, 0, 0), (0, 0, 4, 0, 0), (0, 0, 4, 0, 0))
    yaw = torch.tensor([0.1, math.pi / 4 + 0.1 + math.pi, -0.1])
    _, b, res, direction = refiner.encode(r, torch.zeros(3, 3), torch.ones(3, 3), yaw)
    assert b.tolist() == [0, 1, 3]
    assert direction.tolist() == [0.0, 1.0, 1.0]  # -0.1 is 2 pi - 0.1: the second half turn
    step = math.pi / 4
    assert res.tolist() == pytest.approx([0.1 / step - 0.5, 0.1 / step - 0.5, (math.pi - 0.1 - 3 * step) / step - 0.5], abs=1e-5)


def boxes(*rows, sample_boxes=None) -> Boxes:
    """rows of (x, y, z, l, w, h, yaw, label)."""
    t = torch.tensor(rows, dtype=torch.float32).reshape(-1, 8)
    return Boxes.create(t[:, :3], t[:, 3:6], t[:, 6], t[:, 7].long())


def test_assign_roles():
    b0 = boxes((0, 0, -1, 3.9, 1.6, 1.5, 0.3, 0), (10, 0, -1, 3.9, 1.6, 1.5, 0.0, IGNORE))
    b1 = boxes((0, 0, -1, 0.8, 0.6, 1.7, 0.0, 1))
    diag = math.hypot(3.9, 1.6)
    r = rois((0.2, 0, diag, 0, 0),  # the car: foreground
             (0, 0, diag, 1, 0),  # a pedestrian proposal on the car: background
             (10, 0, diag, 0, 0),  # the IGNORE box: ignored
             (30, 0, diag, 0, 0),  # nothing: background
             (0, 0, 1.0, 1, 1),  # the pedestrian of sample 1
             (0, 0, diag, 0, 1))  # a car proposal in sample 1 overlapping only sample 0's car: background  # fmt: skip
    a = assign(r, [b0, b1], fg_iou=0.3)
    assert a.foreground.tolist() == [True, False, False, False, True, False]
    assert a.ignored.tolist() == [False, False, True, False, False, False]
    assert a.yaw[0] == pytest.approx(0.3) and a.size[4].tolist() == pytest.approx([0.8, 0.6, 1.7])
    none = assign(r, [Boxes.empty(), Boxes.empty()])
    assert not none.foreground.any() and not none.ignored.any()


def test_jitter_rois_surround_the_class_boxes():
    torch.manual_seed(0)
    b = [boxes((0, 0, -1, 3.9, 1.6, 1.5, 0.3, 0), (10, 0, -1, 3.9, 1.6, 1.5, 0.0, IGNORE)), boxes((5, 5, -1, 0.8, 0.6, 1.7, 0, 1))]
    j = jitter_rois(b, copies=50)
    assert len(j) == 100 and j.sample.tolist() == [0] * 50 + [1] * 50 and j.label.tolist() == [0] * 50 + [1] * 50
    assert (j.score == 1).all()
    assert (j.center[:50] - 0).norm(dim=1).median() < 1.5 and (j.center[50:] - 5).norm(dim=1).median() < 0.5
    assert assign(j, b).foreground.float().mean() > 0.6


def test_config_errors():
    with pytest.raises(ConfigError, match="no mean box"):
        PointRefiner(("Car", "Truck"))
    with pytest.raises(ConfigError, match="margin"):
        PointRefiner(CLASSES, margin=0.5)
    refiner = PointRefiner(CLASSES, context_channels=8)
    with pytest.raises(ValueError, match="context"):
        refiner(torch.zeros(1, 4), torch.zeros(1, dtype=torch.long), rois((0, 0, 1, 0, 0)))


def surface_points(b: Boxes, per_box: int, g: torch.Generator) -> torch.Tensor:
    """Points on the two sides of each box facing a sensor at the origin, and on its top (x, y, z, i)."""
    out = []
    for i in range(len(b)):
        (x, y, z), (l, w, h), yaw = b.center[i].tolist(), b.size[i].tolist(), float(b.yaw[i])
        u = torch.rand(per_box, 3, generator=g) - 0.5
        face = torch.randint(0, 3, (per_box,), generator=g)
        lx = torch.where(face == 0, -0.5 * torch.sign(torch.tensor(x * math.cos(yaw) + y * math.sin(yaw))), u[:, 0]) * l
        ly = torch.where(face == 1, -0.5 * torch.sign(torch.tensor(-x * math.sin(yaw) + y * math.cos(yaw))), u[:, 1]) * w
        lz = torch.where(face == 2, torch.full_like(u[:, 2], 0.5), u[:, 2]) * h
        px = x + lx * math.cos(yaw) - ly * math.sin(yaw)
        py = y + lx * math.sin(yaw) + ly * math.cos(yaw)
        out.append(torch.stack([px, py, z + lz, torch.full_like(px, 0.3)], 1))
    return torch.cat(out)


def scene(g: torch.Generator, n: int) -> Boxes:
    label = torch.randint(0, 2, (n,), generator=g)
    size = torch.where(label[:, None] == 0, torch.tensor([4.2, 1.8, 1.6]), torch.tensor([0.8, 0.7, 1.8]))
    size = size * (1 + 0.1 * torch.randn(n, 3, generator=g))
    ang = torch.rand(n, generator=g) * 2 * math.pi
    r = 6 + torch.rand(n, generator=g) * 20
    center = torch.stack([r * ang.cos(), r * ang.sin(), -1.0 + 0.3 * torch.randn(n, generator=g)], 1)
    yaw = (torch.rand(n, generator=g) * 2 - 1) * math.pi
    return Boxes.create(center, size, yaw, label)


def test_the_stage_alone_fits_boxes_made_of_points():
    """Trained on jittered squares around boxes of surface points, the stage finds their boxes (3D IoU)."""
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(1)
    frames = [scene(g, 6) for _ in range(4)]
    pts = [surface_points(b, 200, g) for b in frames]
    points = torch.cat(pts)
    point_sample = torch.cat([torch.full((len(p),), i) for i, p in enumerate(pts)])
    refiner = PointRefiner(CLASSES, num_points=64, width=32)
    loss_fn = RefineLoss()
    opt = torch.optim.Adam(refiner.parameters(), lr=3e-3)
    first = None
    def background(k: int) -> RoIs:  # squares where no box is (3 m and more from every box)
        c = (torch.rand(k * 4, 2) * 2 - 1) * 30
        far = torch.stack([(c[:, None, :] - f.center[None, :, :2]).norm(dim=-1).min(1).values > 6 for f in frames], 1)
        smp = torch.randint(0, len(frames), (k * 4,))
        keep = far[torch.arange(k * 4), smp]
        c, smp = c[keep][:k], smp[keep][:k]
        return RoIs(c, torch.full((len(c),), 4.0), torch.full((len(c),), 0.3), torch.zeros(len(c), dtype=torch.long), smp)

    for step in range(400):
        out = refiner(points, point_sample, RoIs.cat([jitter_rois(frames, copies=4, shift=0.1), background(24)]))
        loss = loss_fn(refiner, out, frames)
        first = first if first is not None else float(loss.total.detach())
        opt.zero_grad()
        loss.total.backward()
        opt.step()
    assert float(loss.total.detach()) < 0.3 * first
    refiner.eval()
    with torch.no_grad():
        r = jitter_rois(frames, copies=1, shift=0.05)
        out = refiner(points, point_sample, r)
        c, s, y = refiner.decode(out)
        a = assign(r, frames)
        iou = paired_iou_3d(torch.cat([c, s, y[:, None]], 1)[a.foreground], torch.cat([a.center, a.size, a.yaw[:, None]], 1)[a.foreground])
        conf = torch.sigmoid(out.iou_logit[a.foreground])
        bg = background(40)
        conf_bg = torch.sigmoid(refiner(points, point_sample, bg).iou_logit)
    assert a.foreground.float().mean() > 0.9
    assert float(iou.median()) > 0.6, iou
    assert float((iou > 0.5).float().mean()) > 0.7
    # the confidence follows the IoU: high on the boxes, low where there is none
    assert float(conf.median()) > 0.5 and float(conf_bg.max()) < 0.2, (conf, conf_bg)

"""ragno.evaluation.diagnostics: object records against hand-made network outputs, and the gradient norms."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from ragno.data.grid import BEVGrid
from ragno.data.targets import build_targets
from ragno.evaluation.diagnostics import _sample_records, breakdown, merge_shares, summarise
from ragno.models.decode import decode
from ragno.compose.module import component_grad_norms
from ragno.structures import IGNORE, Boxes

GRID = BEVGrid(x_range=(0.0, 10.0), y_range=(-5.0, 5.0), cell=0.25, out_stride=2)  # 20 x 20 output cells of 0.5 m
CLASSES = ("Car", "Pedestrian", "Cyclist")


def _boxes() -> Boxes:
    center = torch.tensor([[2.3, 0.2, -1.0], [7.1, -3.3, -1.0], [5.0, 3.0, -1.0], [12.0, 0.0, -1.0]])
    size = torch.tensor([[4.0, 1.8, 1.5], [0.6, 0.8, 1.7], [1.8, 0.6, 1.7], [4.0, 1.8, 1.5]])
    label = torch.tensor([0, 1, 2, 0])  # the last is off the grid
    return Boxes.create(center, size, torch.zeros(4), label)


def _perfect() -> tuple[torch.Tensor, torch.Tensor]:
    """Logits that peak exactly on the targets' object cells, regression equal to the targets."""
    t = build_targets(_boxes(), GRID, 3)
    logits = torch.where(t.heatmap == 1, torch.full_like(t.heatmap, 5.0), torch.full_like(t.heatmap, -8.0))
    return logits, t.regression


def test_perfect_output_finds_every_object() -> None:
    logits, reg = _perfect()
    props = decode(logits[None], reg[None], GRID, top_k=20)[0]
    shares = torch.stack([torch.full_like(logits, 0.2), torch.full_like(logits, 0.3), torch.full_like(logits, 0.5)])
    recs = _sample_records("f", logits, reg, shares, _boxes(), props, GRID, near=1, iou=0.5)
    assert len(recs) == 3  # the box off the grid is not an object of the grid
    assert [r.label for r in recs] == [0, 1, 2]
    for r in recs:
        assert r.peak and r.peak_offset == 0 and r.found and not r.wrong_class
        assert r.rank >= 0 and r.best_iou > 0.999
        assert abs(r.err_dx) < 1e-5 and abs(r.err_dy) < 1e-5 and abs(r.err_s) < 1e-5
        assert r.score > 0.99
        assert r.merge_weights == pytest.approx((0.2, 0.3, 0.5))
    s = summarise(recs, CLASSES)
    assert s["all"]["objects"] == 3 and s["all"]["found"] == 1.0 and s["all"]["peak"] == 1.0
    assert s["Car"]["merge_out4"] == pytest.approx(0.5)


def test_points_inside_each_box_and_recall_by_points_and_range() -> None:
    logits, reg = _perfect()
    props = decode(logits[None], reg[None], GRID, top_k=20)[0]
    b = _boxes()
    # 7 points inside the car (2.3, 0.2, -1), 1 inside the pedestrian, 0 in the cyclist, 3 far outside everything
    pts = torch.cat([b.center[0] + torch.linspace(-1.0, 1.0, 7)[:, None] * torch.tensor([1.0, 0.3, 0.2]),
                     b.center[1:2] + 0.1, torch.tensor([[9.0, -4.0, 0.0]] * 3)])
    recs = _sample_records("f", logits, reg, None, b, props, GRID, near=1, iou=0.5, points=pts)
    assert [r.points for r in recs] == [7, 1, 0]
    assert [r.points for r in _sample_records("f", logits, reg, None, b, props, GRID, 1, 0.5)] == [-1, -1, -1]
    # the car missed: its recall by bins shows it
    miss = [r if r.label != 0 else type(r)(**{**r.__dict__, "found": False, "peak": False}) for r in recs]
    rows = {(r["class"], r["by"], r["bin"]): r for r in breakdown(miss, CLASSES)}
    assert rows[("Car", "points", "5-19")]["objects"] == 1 and rows[("Car", "points", "5-19")]["found"] == 0.0
    assert rows[("Pedestrian", "points", "1-4")]["found"] == 1.0 and rows[("Cyclist", "points", "0")]["objects"] == 1
    assert rows[("Car", "range", "0-20 m")]["objects"] == 1 and ("Car", "points", "0") not in rows
    assert sum(r["objects"] for r in breakdown(miss, CLASSES) if r["by"] == "range") == 3


def test_wrong_class_missing_peak_and_size_error() -> None:
    logits, reg = _perfect()
    logits, reg = logits.clone(), reg.clone()
    b = _boxes()
    ix, iy = GRID.cell_index(b.center[:, :2], out=True)
    # The cyclist's peak moves to the pedestrian channel; the car's side is predicted 50 % too large.
    logits[2, ix[2], iy[2]] = -8.0
    logits[1, ix[2], iy[2]] = 5.0
    reg[2, ix[0], iy[0]] *= 1.5
    props = decode(logits[None], reg[None], GRID, top_k=3)[0]  # the three peaks, no plateau cell
    recs = _sample_records("f", logits, reg, None, b, props, GRID, near=1, iou=0.5)
    car, ped, cyc = recs
    assert car.peak and not car.found and 0 < car.best_iou < 0.5  # (1 / 1.5)^2 = 0.44
    assert math.isclose(car.err_s, 0.5 * car.side, rel_tol=1e-5)
    assert ped.found and not ped.wrong_class
    assert not cyc.peak and cyc.peak_offset == math.inf and cyc.wrong_class and not cyc.found and cyc.rank == -1
    s = summarise(recs, CLASSES)
    assert s["Cyclist"]["wrong_class"] == 1.0 and s["Car"]["s_rel_err_median"] > 0.49


def test_ignore_boxes_are_not_objects() -> None:
    b = _boxes()
    b = b.replace(label=torch.tensor([IGNORE, 1, 2, 0]))
    logits, reg = _perfect()
    props = decode(logits[None], reg[None], GRID, top_k=20)[0]
    assert [r.label for r in _sample_records("f", logits, reg, None, b, props, GRID, 1, 0.5)] == [1, 2]


def test_merge_shares() -> None:
    stack = torch.tensor([[1.0, 0.0], [3.0, 0.0], [2.0, 0.0]])  # [S=3, 2]
    soft = merge_shares(stack, "softmax")
    torch.testing.assert_close(soft[:, 0], torch.softmax(torch.tensor([1.0, 3.0, 2.0]), 0))
    mx = merge_shares(stack, "max")
    assert mx[:, 0].tolist() == [0.0, 1.0, 0.0]
    torch.testing.assert_close(mx[:, 1], torch.full((3,), 1 / 3))  # a tie splits evenly


def test_component_grad_norms() -> None:
    net = nn.Sequential()
    net.add_module("a", nn.Linear(2, 1, bias=False))
    net.add_module("b", nn.Linear(1, 1, bias=False))
    net.add_module("frozen", nn.Linear(1, 1))
    with torch.no_grad():
        net.a.weight.copy_(torch.tensor([[3.0, 4.0]]))
        net.b.weight.fill_(2.0)
    x = torch.tensor([[1.0, 1.0]])
    net.b(net.a(x)).sum().backward()  # d/dA = b * x = (2, 2); d/dB = A x = 7
    norms = component_grad_norms(net)
    assert set(norms) == {"a", "b", "total"}
    assert math.isclose(float(norms["a"]), math.sqrt(8), rel_tol=1e-6)
    assert math.isclose(float(norms["b"]), 7.0, rel_tol=1e-6)
    assert math.isclose(float(norms["total"]), math.sqrt(57), rel_tol=1e-6)


def test_ragno_diagnose_end_to_end(tiny_synthetic_root, tmp_path) -> None:
    """``ragno diagnose`` on a trained checkpoint: one record per class object on the grid of the split,
    the summary and the pictures written, the training run's gradient norms read back."""
    import json

    from conftest import tiny_data_overrides, train_tiny

    from ragno.cli import main
    from ragno.data.build import build_dataset
    from ragno.compose.inference import load_model

    tiny_checkpoint = train_tiny(tiny_synthetic_root, tmp_path / "run", "model=3d_all", "trainer.log_every_n_steps=1")
    out = tmp_path / "diag"
    rc = main(["diagnose", f"ckpt={tiny_checkpoint}", *tiny_data_overrides(tiny_synthetic_root), "split=train", "pictures=1",
               f"hydra.run.dir={out}"])
    assert rc == 0
    d = json.loads((out / "diagnose.json").read_text())
    model = load_model(tiny_checkpoint)
    grid: BEVGrid = model.grid
    ds = build_dataset(model.cfg, "train")
    items = [ds[i] for i in range(len(ds))]
    expected = sum(int(((it.sample.boxes.label >= 0) & grid.inside(it.sample.boxes.center[:, :2])).sum()) for it in items)
    assert len(d["objects"]) == expected == d["summary"]["all"]["objects"] > 0
    assert sum(d["summary"][c]["objects"] for c in model.classes) == expected
    assert d["frames"] == len(ds)
    assert len(list((out / "heatmaps").glob("*.png"))) == 1
    assert all(o["points"] >= 0 for o in d["objects"]) and any(o["points"] > 0 for o in d["objects"])
    assert sum(r["objects"] for r in d["breakdown"] if r["by"] == "points") == expected
    assert {"cls_head", "reg_head", "total"} <= set(d["grad_norms"]) and all(v > 0 for _, v in d["grad_norms"]["total"])
    rc = main(["diagnose", f"ckpt={tiny_checkpoint}", *tiny_data_overrides(tiny_synthetic_root), "frames=0", f"hydra.run.dir={out}"])
    assert rc == 2

"""R-AGNO-RPN with the second stage (ragno.models.two_stage): BEV context sampling, the batch's
points, the joint module on hand-made samples, and `ragno train refine=points` from the command line."""

from __future__ import annotations

import json
import math
from pathlib import Path

import lightning as L
import pytest
import torch
from conftest import tiny_data_overrides

from ragno.compose.module import RPNModule, model_components
from ragno.data.grid import BEVGrid
from ragno.models.decode import decode
from ragno.models.losses import RPNLoss
from ragno.models.refine import PointRefiner
from ragno.models.rpn import build_rpn
from ragno.models.two_stage import TwoStage, TwoStageLoss, sample_bev

from factories import fake_datamodule

GRID = BEVGrid(cell=0.5, out_stride=4)  # 25 x 25 output cells of 2 m
CLASSES = ("Car", "Pedestrian", "Cyclist")


def test_sample_bev_is_bilinear_on_cell_centres():
    grid = BEVGrid(x_range=(0.0, 8.0), y_range=(-4.0, 4.0), cell=0.5, out_stride=4)  # 4 x 4 cells of 2 m
    ix, iy = torch.meshgrid(torch.arange(4.0), torch.arange(4.0), indexing="ij")
    feats = torch.stack([ix, iy])[None].repeat(2, 1, 1, 1)  # channel 0 = ix, channel 1 = iy
    feats[1] *= 10
    center = torch.tensor([[1.0, -3.0], [2.0, -2.0], [5.0, 1.0], [100.0, 0.0]])  # cell (0, 0), between, cell (2, 2), off
    out = sample_bev(feats, grid, center, torch.tensor([0, 0, 1, 0]))
    assert out[0].tolist() == [0.0, 0.0]
    assert out[1].tolist() == [0.5, 0.5]
    assert out[2].tolist() == [20.0, 20.0]
    assert out[3].tolist() == [3.0, 1.5]  # the edge repeats: ix clamped to 3, iy 1.5


def test_batch_carries_every_samples_points():
    dm = fake_datamodule(GRID, n=4, batch_size=2)
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    assert batch.points.shape[1] == 4 and batch.points.shape[0] == batch.point_sample.shape[0]
    assert set(batch.point_sample.tolist()) == {0, 1}
    assert bool((batch.point_sample[1:] >= batch.point_sample[:-1]).all())  # sample after sample


def two_stage_module(width: int = 16) -> RPNModule:
    rpn = build_rpn("none", "ndt", "none", merge="softmax", width=width, grid=GRID)
    refiner = PointRefiner(CLASSES, context_channels=tuple(rpn.fusion.out_channels)[-1], num_points=32, width=16)
    net = TwoStage(rpn, refiner, GRID, top_k=10, jitter=4)
    return RPNModule(net, GRID, loss=TwoStageLoss(RPNLoss(), refiner), lr=3e-3, one_cycle=False)


def test_joint_training_lowers_both_losses_and_decodes_boxes():
    L.seed_everything(0)
    module = two_stage_module()
    assert {"rpn", "refine", "encoder"} <= set(model_components(module.model))
    dm = fake_datamodule(GRID, n=4)
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    torch.manual_seed(1)
    with torch.no_grad():
        before = module.loss(module.model(batch), batch)
    trainer = L.Trainer(max_steps=60, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, limit_val_batches=0, accelerator="cpu")  # fmt: skip
    trainer.fit(module, datamodule=dm)
    assert "train/refine_total" in trainer.callback_metrics and "train/refine_iou" in trainer.callback_metrics
    torch.manual_seed(1)
    with torch.no_grad():
        after = module.loss(module.model(batch), batch)
    assert float(after.refine.total) < 0.5 * float(before.refine.total)
    assert float(after.cls) < float(before.cls)
    module.eval()
    with torch.no_grad():
        out = module.model(batch)
        props = module.propose(out, top_k=5)
        again = module.propose(module.model(batch), top_k=5)
    assert len(props) == batch.size
    for p, q in zip(props, again):
        assert p.box is not None and p.box.shape == (len(p), 7) and len(p) <= 5
        assert bool((p.score[1:] <= p.score[:-1]).all())
        assert torch.allclose(p.side, torch.hypot(p.box[:, 3], p.box[:, 4]))
        assert torch.equal(p.center, p.box[:, :2])
        assert torch.equal(p.box, q.box)  # evaluation is deterministic
        assert bool((p.box[:, 6].abs() <= math.pi + 1e-6).all())
    first = module.propose(out, top_k=5, stage="rpn")  # the first stage's squares, as the RPN alone decodes them
    assert all(p.box is None and len(p) <= 5 for p in first)
    with torch.no_grad():
        rpn_alone = module.model.rpn.heads(module.model.rpn.pyramid(batch))
    alone = decode(rpn_alone.heatmap, rpn_alone.regression, GRID, top_k=5)
    for p, q in zip(first, alone):
        assert torch.allclose(p.center, q.center) and torch.allclose(p.score, q.score) and torch.equal(p.label, q.label)
    with pytest.raises(ValueError, match="stage"):
        module.propose(out, stage="second")


def test_two_stage_needs_an_rpn_with_a_pyramid():
    refiner = PointRefiner(CLASSES)
    with pytest.raises(TypeError, match="pyramid"):
        TwoStage(torch.nn.Linear(2, 2), refiner, GRID)


@pytest.mark.slow
def test_ragno_train_refine_points_then_eval(tiny_synthetic_root: Path, tmp_path: Path):
    from ragno.cli import main

    run = tmp_path / "run"
    rc = main(["train", *tiny_data_overrides(tiny_synthetic_root), "net.width=8", "trainer.max_epochs=1", "model=3d_all",
               "refine=points", "refine.width=16", "refine.num_points=32", "trainer.enable_progress_bar=false",
               "trainer.enable_model_summary=false", "trainer.log_every_n_steps=1", f"hydra.run.dir={run}"])  # fmt: skip
    assert rc == 0
    ckpt = torch.load(run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    assert any(k.startswith("model.refiner.") for k in ckpt["state_dict"]) and ckpt["ragno"]["config"]["refine"]["name"] == "points"
    header = (run / "csv" / "metrics.csv").read_text().splitlines()[0]
    assert "train/refine_total" in header
    data = [*tiny_data_overrides(tiny_synthetic_root), "split=train"]
    out = tmp_path / "eval"
    assert main(["eval", f"ckpt={run}", *data, "eval.layers=null", "eval.topk=50", f"hydra.run.dir={out}"]) == 0
    row = json.loads((out / "eval.json").read_text())["rows"][0]
    assert row["kitti"] is not None and row["kitti3d"] is not None  # KITTI's BEV and 3D AP of the refined boxes
    assert row["kitti3d"]["num_gt"] == row["kitti"]["num_gt"] and row["kitti"]["num_gt"]["Car"]["moderate"] > 0
    assert (out / "eval_kitti3d.csv").is_file() and (out / "eval_kitti.csv").is_file()
    # eval.stage=rpn: the same checkpoint's first-stage squares (no boxes: no KITTI measure)
    first = tmp_path / "eval_rpn"
    assert main(["eval", f"ckpt={run}", *data, "eval.layers=null", "eval.topk=50", "eval.stage=rpn", f"hydra.run.dir={first}"]) == 0
    rpn_row = json.loads((first / "eval.json").read_text())["rows"][0]
    assert rpn_row["kitti3d"] is None and rpn_row["num_gt"] == row["num_gt"]
    # predict writes the refined boxes as full KITTI label lines; scoring them with results= gives the same
    pred = tmp_path / "predict"
    assert main(["predict", f"ckpt={run}", *data, "top_k=50", f"hydra.run.dir={pred}"]) == 0
    lines = [ln.split() for f in sorted((pred / "predictions" / "train").glob("*.txt")) for ln in f.read_text().splitlines()]
    assert lines and all(len(ln) == 16 for ln in lines)
    assert len({ln[14] for ln in lines}) > 1  # rotation_y: the boxes' own headings, not the squares' 0
    res = tmp_path / "results"
    assert main(["eval", f"results={pred / 'predictions' / 'train'}", *data, f"hydra.run.dir={res}"]) == 0
    got = json.loads((res / "eval.json").read_text())["rows"][0]
    for key in ("kitti", "kitti3d"):
        assert got[key]["num_gt"] == row[key]["num_gt"]
        for c, by_d in row[key]["ap"].items():
            for d, v in by_d.items():
                a, b = v["r40"], got[key]["ap"][c][d]["r40"]
                assert (math.isnan(a) and math.isnan(b)) or abs(a - b) < 1e-6, (key, c, d, a, b)


@pytest.mark.slow
def test_refined_model_on_nuscenes_data_gets_nuscenes_box_measure(tmp_path: Path):
    """On nuScenes-layout data (the simulated one: the same reader as data=nuscenes) a refined checkpoint
    is also scored by nuScenes' detection measure of its boxes."""
    from ragno.cli import main

    data = ["data=synthetic_nuscenes", f"data.root={tmp_path / 'data'}", "data.frames=4", "data.frames_per_scene=2",
            "data.val_fraction=0.5", "data.workers=1", "data.sim.surround_width=160", "data.sim.surround_height=90",
            "data.sim.azimuth_res_deg=0.5", "data.loader.num_workers=0"]  # fmt: skip
    run = tmp_path / "run"
    assert main(["train", *data, "model=3d_all", "scale=cpu", "net.width=8", "trainer.max_epochs=1", "refine=points",
                 "refine.width=16", "refine.num_points=32", "trainer.enable_progress_bar=false",
                 "trainer.enable_model_summary=false", f"hydra.run.dir={run}"]) == 0  # fmt: skip
    out = tmp_path / "eval"
    assert main(["eval", f"ckpt={run}", *data, "split=train", "eval.layers=[32,8]", "eval.topk=40", f"hydra.run.dir={out}"]) == 0
    rows = json.loads((out / "eval.json").read_text())["rows"]
    assert [r["layers"] for r in rows] == [32, 8]
    for r in rows:
        n = r["nuscenes"]
        assert r["kitti"] is None and n is not None  # not KITTI-layout data: nuScenes' measure instead
        assert n["num_gt"]["Car"] == r["num_gt"]["Car"] > 0  # the same ground truth as the paper's measure
        assert set(n["ap"]["Car"]) == {"0.5", "1", "2", "4"} and 0.0 <= n["class_ap"]["Car"] <= 1.0
        assert set(n["mean_errors"]) == {"ATE", "ASE", "AOE"}
    lines = (out / "eval_nuscenes.csv").read_text().splitlines()
    assert lines[0].startswith("detector,layers,class,AP_0.5m") and len(lines) == 1 + 2 * 3
    assert (out / "eval_nuscenes.png").is_file()
    # eval.nuscenes=false leaves it out
    off = tmp_path / "off"
    assert main(["eval", f"ckpt={run}", *data, "split=train", "eval.layers=null", "eval.nuscenes=false", f"hydra.run.dir={off}"]) == 0
    assert json.loads((off / "eval.json").read_text())["rows"][0]["nuscenes"] is None


@pytest.mark.slow
def test_whole_detector_overfits_a_few_frames(tmp_path: Path):
    """3D_all + refine=points, trained jointly on 3 simulated frames (8-12 objects each, all in the camera's
    view within 30 m; 600 epochs at batch 1, 4 min here) fits them: KITTI's BEV AP|R40 near 1 for every class
    and difficulty present, the 3D AP too for pedestrians and cyclists, and above 0.8 for cars (0.85-0.89
    measured: the centres and lengths of occluded or cut-off cars from a random draw of their points are off
    by 0.1-0.3 m, which IoU 0.7 in 3D does not forgive; at 300 epochs 0.64-1.0 over runs). The frames are
    scored 42 times over (a split file that repeats them): with N <= 40 ground truths the devkit's AP|R40
    cannot exceed (N - 1) / 40, whatever the boxes (one cyclist: 0)."""
    from ragno.cli import main

    root = tmp_path / "data"
    data = ["data=synthetic", f"data.root={root}", "data.frames=4", "data.val_fraction=0.25", "data.workers=1",
            "data.sim.azimuth_res_deg=0.5", "data.sim.num_labelled=[8,12]", "data.sim.front_fraction=1.0",
            "data.sim.max_distance=30", "data.loader.num_workers=0"]  # fmt: skip
    run = tmp_path / "run"
    assert main(["train", *data, "model=3d_all", "net.width=8", "refine=points", "refine.width=32", "refine.num_points=64",
                 "data.loader.batch_size=1", "trainer.max_epochs=600", "trainer.check_val_every_n_epoch=1000",
                 "trainer.enable_progress_bar=false",
                 "trainer.enable_model_summary=false", f"hydra.run.dir={run}"]) == 0  # fmt: skip
    (folder,) = [p.parent for p in root.glob("*/training")]
    frames = (folder / "ImageSets" / "train.txt").read_text().split()
    assert len(frames) == 3
    split = tmp_path / "repeated.txt"
    split.write_text("\n".join(frames * 42) + "\n")
    out = tmp_path / "eval"
    assert main(["eval", f"ckpt={run}", "data=kitti", f"data.root={folder}", f"data.splits.val={split}", "data.loader.num_workers=0",
                 "eval.layers=null", "eval.topk=50", f"hydra.run.dir={out}"]) == 0  # fmt: skip
    row = json.loads((out / "eval.json").read_text())["rows"][0]
    bev, k3d = row["kitti"], row["kitti3d"]
    present = [(c, d) for c in ("Car", "Pedestrian", "Cyclist") for d in ("easy", "moderate", "hard") if k3d["num_gt"][c][d] > 0]
    assert ("Car", "moderate") in present and ("Pedestrian", "moderate") in present
    for c, d in present:
        assert bev["ap"][c][d]["r40"] >= 0.95, (c, d, bev["ap"][c])
        assert k3d["ap"][c][d]["r40"] >= (0.8 if c == "Car" else 0.95), (c, d, k3d["ap"][c], k3d["num_gt"][c])
    assert row["mAP"] >= 0.95  # the squares of the boxes: the paper's measure

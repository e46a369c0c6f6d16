"""Targets, decode and the metric line up, and R-AGNO-RPN learns: a few minutes of training beat an AP floor.

* Decoding the target maps themselves (heatmap as logits, the regression targets) through
  ``decode`` and ``BEVAveragePrecision`` must give AP = 1 for every class present: every object
  centre is a local maximum of score 1, its regression gives back the exact square. Checked on
  every real KITTI frame under ``$RAGNO_REAL_DATA`` and on generated synthetic frames.
"""

from __future__ import annotations

import json
from pathlib import Path

import lightning as L
import pytest
import torch
from conftest import tiny_data_overrides
from hydra import compose, initialize_config_module

from ragno.compose.build import build_module
from ragno.cli import main
from ragno.data.build import build_datamodule, build_dataset, grid_from_config
from ragno.data.collate import collate
from ragno.evaluation.metrics import BEVAveragePrecision
from ragno.models.decode import decode
from ragno.compose.module import boxes_on_grid

from factories import all_kitti_frames_split


def _compose(overrides: list[str]):
    with initialize_config_module("ragno.conf", version_base=None):
        return compose("train", overrides=overrides)


def _target_ap(cfg, split: str) -> dict[str, float]:
    """AP per class of the decoded target maps of every frame of ``split``."""
    grid = grid_from_config(cfg)
    ds = build_dataset(cfg, split, train=False)
    metric = BEVAveragePrecision(classes=tuple(cfg.data.classes))
    inside = 0
    for i in range(len(ds)):
        b = collate([ds[i]])
        logits = torch.logit(b.heatmap.clamp(1e-6, 1 - 1e-6))
        props = decode(logits, b.regression, grid, top_k=int(cfg.top_k))
        metric.update(props, boxes_on_grid(b.boxes, grid), b.dontcare, b.lidar_to_image)
        inside += sum(int(((bx.label >= 0) & grid.inside(bx.center[:, :2])).sum()) for bx in b.boxes)
    assert inside > 0, f"no labelled object on the grid in split {split}"
    return {k: float(v) for k, v in metric.compute().items()}


def _all_present_one(ap: dict[str, float]) -> None:
    present = {k: v for k, v in ap.items() if k.startswith("AP/") and v == v}  # NaN: class absent
    assert present, ap
    for k, v in present.items():
        assert v == pytest.approx(1.0), (k, ap)


@pytest.mark.parametrize("scale", ["paper", "cpu"])
def test_decoded_targets_give_ap_one_on_kitti(kitti_root: Path, tmp_path: Path, scale: str) -> None:
    split = all_kitti_frames_split(kitti_root, tmp_path)
    cfg = _compose(["data=kitti", f"data.root={kitti_root}", f"data.splits.val={split}", f"scale={scale}"])
    # Class boxes beyond the grid are ignored, as in validation (RPNModule); some are inside.
    ap = _target_ap(cfg, "val")
    _all_present_one(ap)


def test_decoded_targets_give_ap_one_on_synthetic(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("RAGNO_CACHE", str(tmp_path))
    cfg = _compose(["data.frames=6", "data.val_fraction=0.5", "data.workers=1", "data.loader.num_workers=0"])
    _all_present_one(_target_ap(cfg, "val"))


# R-AGNO-RPN (3D_all, the CPU scale's recipe, net.prior=0.1) on 48 small synthetic frames (36 train,
# 12 val), 30 epochs of 9 steps, one thread: about 3-5 minutes. Measured validation AP Car / mAP over
# seeds 0, 1, 2 (the learning study's floor_3d_all_prior01 arm, `ragno study study=learning`): 86.5 /
# 53.2 %, 86.0 / 48.6 %, 82.4 / 47.0 % (85.0 ± 2.3 / 49.6 ± 3.2); the untrained network scores 0. With
# the prior 0.01 (arm floor_3d_all): 71.9 / 40.0, 81.5 / 38.6, 79.9 / 31.3 %; the initialisation before
# the fix (net.init=legacy, arm floor_3d_all_legacy): 16.8 ± 10.1 / 9.0 ± 3.6 %. The floor sits under the
# weakest seed by about one standard deviation of the arm (this test's own run is one more draw: the
# code's float rounding differs from the study's run), so a regression in learning fails here: the
# prior 0.01's mean mAP (36.7) and the legacy init are below it.
RAGNO_CAR_FLOOR, RAGNO_MAP_FLOOR = 0.78, 0.43
RAGNO_RUN = ["model=3d_all", "threads=1", "trainer.max_epochs=30", "trainer.check_val_every_n_epoch=30"]


@pytest.mark.slow
def test_a_few_minutes_of_training_beat_an_ap_floor(tmp_path: Path) -> None:
    data = [*tiny_data_overrides(tmp_path / "data", frames=48), "data.val_fraction=0.25"]
    run = tmp_path / "run"
    rc = main(["train", *data, *RAGNO_RUN, "trainer.enable_model_summary=false", "trainer.enable_progress_bar=false",
               f"hydra.run.dir={run}"])
    assert rc == 0
    metrics = json.loads((run / "metrics.json").read_text())["metrics"]
    cfg = _compose([*data, *RAGNO_RUN])
    L.seed_everything(0)
    trainer = L.Trainer(logger=False, enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False, accelerator="cpu")
    untrained = trainer.validate(build_module(cfg), datamodule=build_datamodule(cfg), verbose=False)[0]
    assert untrained["val/AP/Car"] < RAGNO_CAR_FLOOR and untrained["val/mAP"] < RAGNO_MAP_FLOOR, untrained
    assert metrics["val/AP/Car"] >= RAGNO_CAR_FLOOR and metrics["val/mAP"] >= RAGNO_MAP_FLOOR, metrics


"""Targets, decode and the metric line up (the AP-floor training test is still to come).

* Decoding the target maps themselves (heatmap as logits, the regression targets) through
  ``decode`` and ``BEVAveragePrecision`` must give AP = 1 for every class present: every object
  centre is a local maximum of score 1, its regression gives back the exact square. Checked on
  every real KITTI frame under ``$RAGNO_REAL_DATA`` and on generated synthetic frames.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_module

from ragno.data.build import build_dataset, grid_from_config
from ragno.data.collate import collate
from ragno.metrics import BEVAveragePrecision
from ragno.models.decode import decode
from ragno.module import boxes_on_grid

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

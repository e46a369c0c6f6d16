"""Every preset trains one batch and validates (fast_dev_run) on synthetic data, through ``ragno train``'s task."""

from __future__ import annotations

import json

import pytest
from hydra import compose, initialize_config_module

from ragno.tasks.train import run

PRESETS = ["cam3d_all", "cam3d_few", "cam_all", "cam_few", "3d_all", "3d_few", "pp_all", "pp_few"]
# Small synthetic frames (a 310 x 94 KITTI camera, coarser azimuth step) generated once per session.
SIM = ["sim.image_width=310", "sim.image_height=94", "sim.azimuth_res_deg=0.5"]


@pytest.fixture(scope="session")
def synthetic_root(tmp_path_factory):
    return tmp_path_factory.mktemp("synthetic_cache")


@pytest.mark.slow
@pytest.mark.parametrize("preset", PRESETS)
def test_preset_fast_dev_run_on_synthetic_data(preset, synthetic_root, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    overrides = [
        "data=synthetic", f"data.root={synthetic_root}", "data.frames=4", "data.val_fraction=0.5", "data.workers=1",
        *(f"data.{o}" for o in SIM), "data.loader.num_workers=0", f"model={preset}", "net.width=8",
        "trainer.fast_dev_run=true", "trainer.enable_model_summary=false", "trainer.enable_progress_bar=false",
    ]
    with initialize_config_module("ragno.conf", version_base="1.3"):
        cfg = compose("train", overrides=overrides)
    metrics = run(cfg)
    assert metrics["global_step"] == 1.0
    assert "val/mAP" in metrics and 0.0 <= metrics["val/mAP"] <= 1.0
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["preset"] == cfg.preset and saved["metrics"]["global_step"] == 1.0


@pytest.mark.slow
@pytest.mark.parametrize("preset", PRESETS)
def test_preset_trains_on_real_nuscenes_split_inside_a_scene(preset, nuscenes_root, tmp_path, monkeypatch):
    """Every preset trains on real nuScenes camera samples with the augmentations of a training (the paper's
    label crops, flip, colour jitter) and validates, on two disjoint keyframe ranges of the folder's first scene."""
    tables = nuscenes_root / "v1.0-mini"
    first = json.loads((tables / "scene.json").read_text())[0]
    name = first["name"]
    n = sum(s["scene_token"] == first["token"] for s in json.loads((tables / "sample.json").read_text()))
    if n < 2:
        pytest.skip(f"the first scene of {nuscenes_root} has {n} keyframe(s): no split inside it")
    monkeypatch.chdir(tmp_path)
    overrides = [
        "data=nuscenes", f"data.root={nuscenes_root}", f"data.splits.train=[{name}:0-{n - 2}]", f"data.splits.val=[{name}:{n - 1}]",
        "data.day_only=false", "data.loader.num_workers=0", "data.loader.batch_size=2", f"model={preset}", "scale=cpu",
        "label_crop=true", "net.width=8",
        "trainer.max_epochs=1", "trainer.limit_train_batches=2", "trainer.limit_val_batches=2", "trainer.enable_model_summary=false",
        "trainer.enable_progress_bar=false", "trainer.num_sanity_val_steps=0",
    ]
    with initialize_config_module("ragno.conf", version_base="1.3"):
        cfg = compose("train", overrides=overrides)
    metrics = run(cfg)
    assert metrics["global_step"] == 2.0
    assert "val/mAP" in metrics and 0.0 <= metrics["val/mAP"] <= 1.0

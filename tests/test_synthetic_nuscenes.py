"""``data=synthetic_nuscenes``: a simulated nuScenes-layout set generated on first use and read by the
nuScenes reader (the pretraining data of a model fine-tuned on real nuScenes)."""

from __future__ import annotations

from pathlib import Path

import pytest

from ragno.data.synthetic.nuscenes_reader import SyntheticNuScenes
from ragno.errors import ConfigError

SMALL = {"surround_width": 160, "surround_height": 90, "azimuth_res_deg": 0.5}


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("synthetic_nuscenes")


def _reader(cache: Path, split: str, **kw) -> SyntheticNuScenes:
    return SyntheticNuScenes(cache, split=split, frames=4, frames_per_scene=2, val_fraction=0.5, sim=SMALL,
                             workers=1, progress=False, **kw)


def test_samples_per_camera_in_disjoint_scene_splits(cache: Path) -> None:
    train, val = _reader(cache, "train"), _reader(cache, "val")
    assert train.report.written == 4 and val.report.written == 0  # generated once, then reused
    assert train.root == val.root and train.root.parent == cache
    # 2 keyframes x 6 cameras per split; the scenes do not overlap
    assert len(train) == len(val) == 12
    keyframes = lambda r: {f.split("/")[0] for f in r.frame_ids}  # noqa: E731
    assert len(keyframes(train)) == 2 and not keyframes(train) & keyframes(val)
    assert len(_reader(cache, "trainval")) == 24
    s = train[0]
    assert s.num_layers == 32 and s.info.dataset == "nuscenes" and s.image_hw == (90, 160)
    assert s.points.shape[0] > 0 and int(s.layer.max()) <= 31


def test_boxes_without_points_are_dropped_and_counted(cache: Path) -> None:
    kept = _reader(cache, "trainval")
    every = _reader(cache, "trainval", min_lidar_points=0)
    n_kept = sum(len(kept[i].boxes) for i in range(len(kept)))
    n_all = sum(len(every[i].boxes) for i in range(len(every)))
    dropped = sum(kept[i].dropped_boxes["few_lidar_points"] for i in range(len(kept)))
    assert dropped > 0 and n_all == n_kept + dropped


def test_unknown_split_is_refused(cache: Path) -> None:
    with pytest.raises(ConfigError, match="train, val and trainval"):
        _reader(cache, "test")


def test_train_config_composes_at_cpu_scale() -> None:
    from hydra import compose, initialize_config_module

    with initialize_config_module("ragno.conf", version_base="1.3"):
        cfg = compose("train", overrides=["data=synthetic_nuscenes", "model=3d_few"])
    assert cfg.voxel.cell == 0.125 and cfg.net.width == 16  # scale=cpu, as data=synthetic
    assert cfg.data.num_layers == 32 and cfg.data.sensor == "hdl32"
    with initialize_config_module("ragno.conf", version_base="1.3"):
        pp = compose("train", overrides=["data=synthetic_nuscenes", "model=pp_all"])
    assert pp.voxel.cell == compose_pp_cpu_cell()


def compose_pp_cpu_cell() -> float:
    from hydra import compose, initialize_config_module

    with initialize_config_module("ragno.conf", version_base="1.3"):
        return float(compose("train", overrides=["data=synthetic", "model=pp_all"]).voxel.cell)

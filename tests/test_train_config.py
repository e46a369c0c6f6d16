"""The train config: presets, overrides, scales, and the network each composition builds."""

from __future__ import annotations

import pytest
from hydra import compose, initialize_config_module

from ragno.compose.build import build_network
from ragno.errors import ConfigError
from ragno.models.fusion import ConcatFusion, LateFusion, NoFusion

PRESETS = {
    "cam3d_all": ("Cam3D_all", ConcatFusion, "NoTrim", ()),
    "cam3d_few": ("Cam3D_few", ConcatFusion, "LayerTrim", ()),
    "cam_all": ("Cam_all", NoFusion, "NoTrim", ("encoder",)),
    "cam_few": ("Cam_few", NoFusion, "LayerTrim", ("encoder",)),
    "3d_all": ("3D_all", NoFusion, "NoTrim", ()),
    "3d_few": ("3D_few", NoFusion, "LayerTrim", ()),
}


def train_cfg(*overrides: str):
    with initialize_config_module("ragno.conf", version_base="1.3"):
        return compose("train", overrides=list(overrides))


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_every_preset_builds_its_network(preset):
    name, fusion, trim, unused = PRESETS[preset]
    cfg = train_cfg(f"model={preset}", "net.width=8")
    assert cfg.preset == name and cfg.trim._target_.endswith(trim)
    net = build_network(cfg)
    assert type(net.fusion) is fusion and net.unused == unused
    assert (net.backbone is None) == preset.startswith("3d")
    if isinstance(net.fusion, NoFusion):
        assert net.fusion.modality == ("lidar" if preset.startswith("3d") else "image")


def test_command_line_choices_win_over_the_preset():
    cfg = train_cfg("model=cam_few", "fusion=concat", "merge=max", "trim=uniform", "net.width=8")
    assert cfg.preset == "Cam_few" and cfg.merge.op == "max" and cfg.trim._target_.endswith("UniformTrim")
    net = build_network(cfg)
    assert isinstance(net.fusion, ConcatFusion) and net.unused == ()
    assert isinstance(build_network(train_cfg("model=cam3d_few", "fusion=late", "net.width=8")).fusion, LateFusion)


@pytest.mark.parametrize(
    "overrides,words",
    [
        (("model=3d_few", "fusion=concat"), ("backbone=none", "fusion=concat")),
        (("model=3d_few", "fusion=late"), ("backbone=none", "fusion=late")),
        (("model=cam3d_few", "encoder=none"), ("encoder=none", "fusion=concat")),
    ],
)
def test_impossible_combinations_fail_naming_the_options(overrides, words):
    with pytest.raises(ConfigError) as e:
        build_network(train_cfg(*overrides))
    for w in words:
        assert w in str(e.value)


def test_scale_follows_the_dataset_unless_chosen():
    from pathlib import Path

    from omegaconf import OmegaConf

    import ragno

    cpu = OmegaConf.load(Path(ragno.__file__).parent / "conf" / "scale" / "cpu.yaml")
    default = train_cfg()
    assert default.data.name == "synthetic" and default.voxel.cell == cpu.voxel.cell and default.net.width == cpu.net.width
    kitti = train_cfg("data=kitti")
    assert kitti.voxel.cell == 0.0625 and kitti.net.width == 64 and kitti.trainer.max_epochs == 100
    small = train_cfg("data=kitti", "scale=cpu", "net.width=8")
    assert small.voxel.cell == cpu.voxel.cell and small.net.width == 8


def test_trainer_arguments_are_overridable_without_plus():
    cfg = train_cfg("trainer.fast_dev_run=true", "trainer.limit_train_batches=4", "trainer.accelerator=gpu", "trainer.devices=8")
    assert cfg.trainer.fast_dev_run is True and cfg.trainer.limit_train_batches == 4 and cfg.trainer.devices == 8

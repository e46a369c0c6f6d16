"""Every config file composes, and every component config instantiates."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import pytest
from hydra import compose, initialize_config_module
from hydra.utils import instantiate

CONF = Path(str(resources.files("ragno") / "conf"))
PRIMARY = sorted(p.stem for p in CONF.glob("*.yaml"))
# Component groups whose every choice is an object with _target_.
COMPONENT_GROUPS = ("trim", "augment", "voxel")


def choices(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF / group).glob("*.yaml"))


def test_configs_are_shipped_inside_the_package():
    assert "inspect" in PRIMARY
    for group in ("data", *COMPONENT_GROUPS):
        assert choices(group), f"no configs in conf/{group}"


@pytest.mark.parametrize("name", PRIMARY)
def test_primary_configs_compose(name):
    with initialize_config_module("ragno.conf", version_base="1.3"):
        cfg = compose(name)
    assert cfg is not None


@pytest.mark.parametrize("group,choice", [(g, c) for g in COMPONENT_GROUPS for c in choices(g)])
def test_component_configs_instantiate(group, choice):
    with initialize_config_module("ragno.conf", version_base="1.3"):
        cfg = compose("inspect", overrides=[f"+{group}={choice}" if group != "voxel" else f"{group}={choice}"])
    obj = instantiate(cfg[group])
    assert callable(obj)


@pytest.mark.parametrize("choice", choices("data"))
def test_data_configs_build_reader_factories_without_touching_disk(choice):
    from ragno.data.build import reader_factory

    with initialize_config_module("ragno.conf", version_base="1.3"):
        cfg = compose("inspect", overrides=[f"data={choice}", "data.root=/does/not/exist"])
    for split in cfg.data.splits:
        factory = reader_factory(cfg, split)
        assert callable(factory)

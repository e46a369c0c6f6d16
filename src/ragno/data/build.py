"""Build the data pipeline from a composed config (groups ``data``, ``sampling``, ``trim``, ``augment``, ``voxel``)."""

from __future__ import annotations

import functools
import logging
import re
from pathlib import Path
from typing import Any

from hydra.utils import get_object, instantiate
from omegaconf import DictConfig, OmegaConf

from ragno.data.datamodule import RagnoDataModule
from ragno.data.fov import FovFilter
from ragno.data.grid import BEVGrid
from ragno.data.gt_sampling import build_bank
from ragno.data.kitti import is_split_file
from ragno.data.pipeline import PipelineDataset, Reader, Stage
from ragno.data.targets import TargetBuilder
from ragno.data.voxelize import Voxelizer
from ragno.errors import ConfigError

log = logging.getLogger(__name__)

def grid_from_config(cfg: DictConfig) -> BEVGrid:
    """The BEV grid of the ``voxel`` config node."""
    v = cfg.voxel
    return BEVGrid(tuple(v.x_range), tuple(v.y_range), float(v.cell), int(v.out_stride))


#: A nuScenes split entry given as ``split=`` (``data.any_split: scenes``): a scene name (``scene-...``), a range of
#: a scene's keyframes (``NAME:A-B``) or a sample token (``ragno.data.nuscenes.KeyframeSelection``).
_SCENE_ENTRY = re.compile(r"[0-9a-f]{32}|scene-\S+|\S+:\S*")


def split_label(split: str) -> str:
    """A ``split=`` value as a name for output folders and tables: a split file's stem, else the name."""
    return Path(split).stem if is_split_file(split) else split


def split_value(cfg: DictConfig, split: str) -> Any:
    """What the reader gets for ``split``: its ``data.splits`` entry ("train", "val", "test"); for a
    dataset with ``data.any_split: true`` any other value as is (KITTI and the synthetic KITTI-format
    data read it as an ImageSets name, "trainval" or the paper's lists, or a split-file path); with
    ``data.any_split: scenes`` (nuScenes) comma-separated scene names, keyframe ranges or sample tokens
    (``scene-0523:30-39``).

    Raises:
        ConfigError: a split the dataset cannot have, naming its entries.
    """
    data = cfg.data
    split = str(split)
    if split in data.splits:
        return data.splits[split]
    kind = data.get("any_split", False)
    if kind == "scenes":  # nuScenes: scene names, keyframe ranges or sample tokens, comma-separated
        if all(_SCENE_ENTRY.fullmatch(e.strip()) for e in split.split(",") if e.strip()):
            return split
    elif bool(kind):
        return split
    hint = " or scene entries such as scene-0523:30-39" if kind == "scenes" else ""
    raise ConfigError(
        f"split={split}: data={data.get('name', '?')} has no such split (data.splits: {', '.join(map(str, data.splits))}{hint}; "
        "add one with data.splits.NAME=...)"
    )


def reader_factory(cfg: DictConfig, split: str):
    """A zero-argument factory of the reader of ``split`` (``split_value``)."""
    value = split_value(cfg, split)
    reader = instantiate(cfg.data.reader)
    return functools.partial(reader, **{cfg.data.split_arg: value})


def build_reader(cfg: DictConfig, split: str) -> Reader:
    """The reader of ``split``."""
    return reader_factory(cfg, split)()


def _maybe(cfg: DictConfig, key: str) -> Any:
    node = OmegaConf.select(cfg, key)
    return instantiate(node) if node is not None else None


def build_sampling(cfg: DictConfig) -> Stage | None:
    """The ground-truth sampling stage of ``sampling`` (``sampling=gt``), its bank made from the training split
    (every sample read once, through the field-of-view filter); None for ``sampling=none`` or a config without
    the group (checkpoints written before it existed).

    Raises:
        ConfigError: ``sampling=gt`` on data without a training split.
    """
    node = OmegaConf.select(cfg, "sampling")
    if node is None or not node.get("enabled", False):
        return None
    if "train" not in cfg.data.splits:
        raise ConfigError(f"sampling=gt: data={cfg.data.get('name', '?')} has no training split to take objects from")
    opts = OmegaConf.to_container(node, resolve=True)
    opts.pop("enabled")
    min_points = opts.pop("min_points", 5)
    reader, fov = build_reader(cfg, "train"), FovFilter()
    bank = build_bank((fov(reader[i]) for i in range(len(reader))), list(cfg.data.classes), min_points)
    log.info("sampling=gt: %d objects with >= %d points in %d training samples: %s", len(bank), min_points, len(reader),
             bank.counts())
    if "cam" in str(cfg.get("preset", "")).lower():
        log.warning("sampling=gt with an image model (%s): the pasted objects have LiDAR points but no image content",
                    cfg.get("preset"))
    return get_object(opts.pop("_target_"))(bank=bank, **opts)  # not instantiate: it would make the bank a config


def train_stages(cfg: DictConfig) -> list[Stage]:
    """Field of view, ground-truth sampling, training trim, augmentation (those configured)."""
    stages: list[Stage] = [FovFilter()]
    sampling = build_sampling(cfg)
    if sampling is not None:
        stages.append(sampling)
    for key in ("trim", "augment"):
        stage = _maybe(cfg, key)
        if stage is not None:
            stages.append(stage)
    return stages


def eval_stages(cfg: DictConfig, eval_trim: Stage | None = None) -> list[Stage]:
    """Field of view, then the test-time trim (``EvenLayers``) if given."""
    return [FovFilter()] + ([eval_trim] if eval_trim is not None else [])


def build_voxelizer(cfg: DictConfig) -> Voxelizer:
    return instantiate(cfg.voxel)


def build_targets(cfg: DictConfig) -> TargetBuilder:
    """The target builder on the config's grid; ``targets.min_overlap`` / ``targets.min_radius`` /
    ``targets.ignore`` when the config has them (checkpoints written before they existed get CenterNet's
    0.1 and 2, and no ignore regions, as they were trained)."""
    t = cfg.get("targets") or {}
    return TargetBuilder(
        grid_from_config(cfg), num_classes=len(cfg.data.classes),
        min_overlap=float(t.get("min_overlap", 0.1)), min_radius=int(t.get("min_radius", 2)),
        ignore=bool(t.get("ignore", False)),
    )


def build_dataset(cfg: DictConfig, split: str, train: bool = False, eval_trim: Stage | None = None) -> PipelineDataset:
    """One processed split, outside Lightning (inspection, benchmarks, tests)."""
    return PipelineDataset(
        build_reader(cfg, split),
        train_stages(cfg) if train else eval_stages(cfg, eval_trim),
        build_voxelizer(cfg),
        build_targets(cfg),
        seed=int(cfg.get("seed", 0)),
        train=train,
    )


def build_datamodule(cfg: DictConfig, eval_trim: Stage | None = None) -> RagnoDataModule:
    """The LightningDataModule of a composed config."""
    data = cfg.data
    lo = data.loader
    return RagnoDataModule(
        train_reader=reader_factory(cfg, "train") if "train" in data.splits else None,
        val_reader=reader_factory(cfg, "val") if "val" in data.splits else None,
        test_reader=reader_factory(cfg, "test") if "test" in data.splits else None,
        train_stages=train_stages(cfg),
        eval_stages=eval_stages(cfg, eval_trim),
        voxelize=build_voxelizer(cfg),
        targets=build_targets(cfg),
        batch_size=int(lo.batch_size),
        val_batch_size=int(lo.val_batch_size),
        num_workers=int(lo.num_workers),
        pin_memory=bool(lo.pin_memory),
        persistent_workers=bool(lo.persistent_workers),
        seed=int(cfg.get("seed", 0)),
    )

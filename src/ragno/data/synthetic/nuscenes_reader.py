"""The ``data=synthetic_nuscenes`` reader: simulated nuScenes-format data, read as real nuScenes is.

The simulated set that prepares a model for nuScenes: the HDL-32E and the six surround cameras, each
keyframe x camera its own sample in the camera's frame (``NuScenesReader``), so a model pretrained on
it sees the same sample geometry, fields of view and point density per sample as on the real scene,
and is fine-tuned there with ``init=`` without any change of configuration but ``data``.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any, Mapping, Sequence

from ragno.data.nuscenes import DEFAULT_CAMERAS, NuScenesReader
from ragno.data.synthetic.cache import cached_dataset, make_sim_config
from ragno.data.synthetic.write_nuscenes import SPLITS
from ragno.errors import ConfigError
from ragno.structures import CLASSES

log = logging.getLogger(__name__)


class SyntheticNuScenes(NuScenesReader):
    """A ``NuScenesReader`` over a simulated nuScenes-layout dataset in a cache folder.

    The dataset lives in ``ROOT/<fingerprint>`` (the generator config's, as ``SyntheticKitti``), is
    generated there on first use (progress bar, resumable) and reused afterwards.

    Args:
        root: cache folder (``~`` expanded). split: "train", "val" or "trainval" (scenes of the
            generated dataset: the last ``val_fraction`` of them are val).
        frames: keyframes in train + val (each gives one sample per camera).
        frames_per_scene: consecutive keyframes per scene. val_fraction: share of the scenes in val.
        sensor: LiDAR preset (32 lasers: "hdl32"). seed: base seed. sim: other ``SimConfig`` fields.
        workers: generation processes (0 = one per core). progress: show a progress bar.
        cameras, classes, min_lidar_points: as ``NuScenesReader``.

    Raises:
        ConfigError: a bad option or split.
        DataError: a cache folder holding something else.
    """

    def __init__(
        self,
        root: str | Path,
        split: str = "train",
        frames: int = 60,
        frames_per_scene: int = 10,
        val_fraction: float = 0.2,
        sensor: str = "hdl32",
        seed: int = 0,
        sim: Mapping[str, Any] | None = None,
        workers: int = 1,
        cameras: Sequence[str] = DEFAULT_CAMERAS,
        classes: Sequence[str] = CLASSES,
        min_lidar_points: int = 1,
        progress: bool = True,
    ) -> None:
        if split not in ("train", "val", "trainval"):
            raise ConfigError(f"split={split!r}: the simulated nuScenes set has the splits train, val and trainval")
        config = make_sim_config("nuscenes", sensor, seed, sim)
        options = {"frames_per_scene": int(frames_per_scene)}
        self.config = config
        with cached_dataset("nuscenes", root, config, frames, val_fraction, workers, progress, options) as (writer, self.report):
            self.fingerprint = self.report.fingerprint
            scenes = json.loads((writer.root / SPLITS).read_text())
            names = scenes["train"] + scenes["val"] if split == "trainval" else scenes[split]
            super().__init__(
                writer.root, version=writer.options()["version"], cameras=cameras, day_only=False, scenes=names or [],
                classes=classes, min_lidar_points=min_lidar_points,
            )
        if self.report.written:
            log.info("synthetic nuScenes cache %s: wrote %d keyframes in %.1f s", writer.root, self.report.written, self.report.seconds)

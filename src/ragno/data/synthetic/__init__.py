"""Scene simulator: urban street scenes seen by a rotating LiDAR and pinhole cameras.

``simulate_frame(SimConfig(...), index) -> SimFrame`` is the entry point (see ``frame``; the records are in ``records``, the LiDAR presets in ``sensors``); the dataset
writers (KITTI / nuScenes layouts) build on its records.
"""

from ragno.data.synthetic.frame import simulate_frame
from ragno.data.synthetic.records import (
    DISTRACTOR_KINDS,
    LABELLED_KINDS,
    CameraModel,
    CameraView,
    ObjectLabel,
    SensorPreset,
    SimConfig,
    SimFrame,
    SimObject,
)

__all__ = [
    "DISTRACTOR_KINDS",
    "LABELLED_KINDS",
    "CameraModel",
    "CameraView",
    "ObjectLabel",
    "SensorPreset",
    "SimConfig",
    "SimFrame",
    "SimObject",
    "simulate_frame",
]

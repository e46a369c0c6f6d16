"""The simulated LiDARs: a sensor's lasers, mount and noise (``SensorPreset``) and the presets by name.

Imported by the simulator's types (``SimConfig`` checks its ``sensor`` against ``PRESETS``) and by the
scanner (``lidar``); it imports nothing of the simulator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ragno.data.layers import HDL64E_TABLE


@dataclass(frozen=True)
class SensorPreset:
    """A rotating multi-laser LiDAR.

    Attributes:
        name (str): "hdl64", "hdl32", "vlp16" or "custom".
        elevations_deg (tuple[float, ...]): elevation of each laser (deg), top laser first, strictly decreasing.
        laser_heights (tuple[float, ...]): height of each laser's origin above the LiDAR origin (m),
            like the HDL-64E's two blocks (zeros for the others).
        mount_height (float): height of the LiDAR origin above the ground under the ego (m).
        azimuth_res_deg (float): angle between two firings of one laser (deg).
        min_range (float): returns nearer than this are dropped (m), like the real sensor's blind zone.
        max_range (float): no return beyond this (m).
        range_noise (float): standard deviation of the Gaussian range noise (m).
        dropout (float): probability that a return is lost (independent per ray).
    """

    name: str
    elevations_deg: tuple[float, ...]
    laser_heights: tuple[float, ...]
    mount_height: float
    azimuth_res_deg: float
    min_range: float = 1.0
    max_range: float = 120.0
    range_noise: float = 0.01
    dropout: float = 0.02

    @property
    def num_layers(self) -> int:
        """Number of lasers (rows of the scan)."""
        return len(self.elevations_deg)


#: nuScenes LIDAR_TOP's ring elevations (deg, top laser first), measured (``PRESETS["hdl32"]``).
HDL32E_ELEVATIONS: tuple[float, ...] = (
    10.666, 9.325, 7.994, 6.665, 5.326, 3.991, 2.654, 1.303, -0.028, -1.360, -2.698, -4.027, -5.357, -6.690, -8.035,
    -9.370, -10.715, -12.050, -13.387, -14.731, -16.066, -17.402, -18.754, -20.084, -21.423, -22.765, -24.097, -25.436,
    -26.774, -28.044, -29.315, -30.630,
)
PRESETS: dict[str, SensorPreset] = {
    # KITTI's Velodyne HDL-64E: the elevation / laser-height model fitted on the real frames.
    "hdl64": SensorPreset(
        name="hdl64",
        elevations_deg=tuple(e for e, _ in HDL64E_TABLE),
        laser_heights=tuple(h for _, h in HDL64E_TABLE),
        mount_height=1.73,
        azimuth_res_deg=360.0 / 2083,
        min_range=2.5,
        max_range=120.0,
        range_noise=0.02,
        dropout=0.02,
    ),
    # nuScenes' Velodyne HDL-32E: the elevations measured on the real scans of scene-0523 (median over returns
    # beyond 2.5 m within 30 deg of sideways, where the motion compensation does not bias them; within 0.104 deg
    # of the data sheet's even spread over +10.67 .. -30.67 deg: docs/results/sim2real.md).
    "hdl32": SensorPreset(
        name="hdl32",
        elevations_deg=HDL32E_ELEVATIONS,
        laser_heights=(0.0,) * 32,
        mount_height=1.84,
        azimuth_res_deg=360.0 / 1084,
        min_range=1.5,
        max_range=100.0,
        range_noise=0.02,
        dropout=0.02,
    ),
    # Velodyne VLP-16: 16 lasers over +15 .. -15 deg, 2 deg apart.
    "vlp16": SensorPreset(
        name="vlp16",
        elevations_deg=tuple(float(e) for e in np.linspace(15.0, -15.0, 16)),
        laser_heights=(0.0,) * 16,
        mount_height=1.73,
        azimuth_res_deg=0.2,
        min_range=1.0,
        max_range=100.0,
        range_noise=0.03,
        dropout=0.02,
    ),
}
